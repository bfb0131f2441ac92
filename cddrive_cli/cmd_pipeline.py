"""`cddrive pipeline`: the whole chain on the synthetic world (or any data root) from one TOML file.

synth -> extract -> build-vocab -> cache-metrics, each stage writing the files the next one reads
(the same stage functions the single commands call). A rerun reuses the world when its config matches and
the metric-cache and target shards already written (for the same vocabulary), and an interrupted world
generation resumes; extract and build-vocab take seconds and are redone (deterministically). `--fresh`
redoes everything. The exit code follows the single commands' rule: 3 when a stage had more failures
than `max_failures` allows (checked once every stage has run).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import config_hash, layer_config, read_toml
from pipelines.core.errors import CddriveError
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.core.manifest import read_manifest
from pipelines.pdm.stages import MetricCacheStageConfig, cache_metrics
from pipelines.scenes.filters import resolve_split
from pipelines.synth.stage import SynthConfig, generate_world
from vocab.build import BuildVocabConfig, run_build_vocab
from vocab.extract import ExtractConfig, run_extract

from .cmd_build_vocab import render_build_vocab
from .cmd_cache_metrics import render_targets
from .console import RichProgress, err, exit_on_failures, handle_errors, out, print_failures

app = typer.Typer()


@dataclass(frozen=True)
class PipelineConfig:
    """out_dir: where everything goes; data_root: an existing data root to use instead of synthesising
    one; vocab_split / targets_split: the splits the vocabulary and the metric targets are built on;
    executor / workers: how sharded stages run; benchmark: v1 or v2 targets; max_failures: failed items a
    stage may have before the exit code is 3 (a count, or a share such as "2%")."""

    out_dir: str = "out/synth"
    data_root: str | None = None
    vocab_split: str = "synth_train"
    targets_split: str = "synth_train"
    executor: str = "process"
    workers: int = 0
    benchmark: str = "v2"
    max_failures: str = "0"


def _reuse_world(root: Path, cfg: SynthConfig) -> bool:
    try:
        manifest = read_manifest(root, stage="synth")
    except CddriveError:
        return False
    return manifest.config_hash == config_hash(cfg)


@app.command("pipeline")
@handle_errors(on_interrupt="finished stages, world logs and metric-cache / target shards are kept; rerun the "
                            "same command to resume")
def pipeline(
    config: Path = typer.Option(..., "--config", help="Pipeline TOML ([pipeline], [synth], [extract], [build_vocab], "
                                                      "[cache_metrics] sections); see examples/synth_pipeline.toml."),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Output directory [pipeline.out_dir]."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Parallel workers (0 = one per core)."),
    fresh: bool = typer.Option(False, "--fresh", help="Redo every stage (the world, the metric cache and the "
                                                      "targets) instead of reusing matching outputs."),
    max_failures: Optional[str] = typer.Option(None, "--max-failures", help="Failed items a stage may have and "
                                                                            "still exit 0: a count or a share (2%) "
                                                                            "[pipeline.max_failures, else 0]."),
) -> None:
    """Run synth -> extract -> build-vocab -> cache-metrics and print the coverage and upper-bound tables."""
    toml = read_toml(config)
    pcfg = layer_config(PipelineConfig, toml.get("pipeline"), {"out_dir": str(out_dir) if out_dir else None,
                                                               "workers": workers, "max_failures": max_failures})
    budget = FailureBudget.parse(pcfg.max_failures)
    checks: list[tuple[int, int, str]] = []  # (failed, attempted, what) per stage
    executor = ExecutorConfig(kind=pcfg.executor, workers=pcfg.workers)
    base = Path(pcfg.out_dir)

    if pcfg.data_root is None:
        scfg = layer_config(SynthConfig, toml.get("synth"))
        root = base / "world"
        if not fresh and _reuse_world(root, scfg):
            err.print(f"[1/4] synth: reusing the world in {root} (same config)")
        else:
            err.print(f"[1/4] synth: {scfg.logs} logs x {scfg.frames_per_log} frames -> {root}")
            summary = generate_world(scfg, root, executor, RichProgress("logs"), overwrite=True, resume=not fresh)
            if summary["resumed_logs"]:
                err.print(f"      resumed an interrupted run: {summary['resumed_logs']} logs were already done")
            print_failures(summary["failures"], root / "failures.parquet")
            checks.append((len(summary["failures"]), summary["counts"]["logs"] + len(summary["failures"]),
                           "synthetic logs"))
        maps_root = root / "maps"
    else:
        root = Path(pcfg.data_root)
        maps_root = root / "maps"
        err.print(f"[1/4] synth: skipped, using data root {root}")

    vocab_split = resolve_split(pcfg.vocab_split, root)
    expert = base / "expert" / f"{vocab_split.name}.parquet"
    err.print(f"[2/4] extract: {vocab_split.name} -> {expert}")
    ecfg = layer_config(ExtractConfig, toml.get("extract"))
    extracted = run_extract(vocab_split, expert, ecfg, executor=executor, progress=RichProgress("logs"))
    print_failures(list(extracted.failures), extracted.failures_path)
    checks.append((len(extracted.failures), extracted.n_scenes + len(extracted.failures), "extracted scenes"))
    out.print(f"expert trajectories: {extracted.n_scenes} scenes from {extracted.n_logs} logs -> {expert}")

    bcfg = layer_config(BuildVocabConfig, toml.get("build_vocab"))
    vocab_dir = base / "vocab"
    err.print(f"[3/4] build-vocab: K = {bcfg.k} -> {vocab_dir}")
    built = run_build_vocab(expert, vocab_dir, bcfg, progress=RichProgress("steps"))
    render_build_vocab(built, bcfg)

    mcfg = layer_config(MetricCacheStageConfig, {"benchmark": pcfg.benchmark,
                                                 "vocab_interval_s": built.vocabulary.interval_s},
                        toml.get("cache_metrics"), {"overwrite": True if fresh else None})
    targets_split = resolve_split(pcfg.targets_split, root)
    targets_dir = base / f"targets_{mcfg.benchmark}"
    err.print(f"[4/4] cache-metrics ({mcfg.benchmark}): {targets_split.name} x {built.vocabulary.K} entries "
              f"-> {targets_dir}")
    targets = cache_metrics(targets_split, maps_root, base / f"metric_cache_{mcfg.benchmark}",
                            built.vocabulary.poses, targets_dir, mcfg, executor=executor,
                            progress=RichProgress(unit="logs"), vocab_source=str(built.vocabulary_path))
    render_targets(targets, targets_split.name, mcfg.benchmark)
    checks.append((len(targets.failures), targets.n_scenes + len(targets.failures), "metric-target scenes"))
    for n_failed, n_attempted, what in checks:
        exit_on_failures(n_failed, n_attempted, budget, what)
