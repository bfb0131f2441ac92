"""`cddrive pipeline`: the whole chain on the synthetic world (or any data root) from one TOML file.

synth -> extract -> build-vocab -> cache-metrics (training and test split) -> cache-features (both) ->
train -> eval (the trained planner beside baseline agents, one table with intervals), each stage writing
the files the next one reads (the same stage functions the single commands call; `train` is `cddrive
train` in a child process, under `[pipeline] train_launcher` such as torchrun). A rerun reuses what is
finished: the world when its config matches, metric-cache, target and feature shards already written, a
finished training run of the same config and data (an interrupted one is resumed), and finished
evaluations of the same checkpoint, and an interrupted world generation resumes; extract and
build-vocab take seconds and are redone (deterministically). `--fresh` redoes everything; `[pipeline]
until` stops after a stage. The exit code follows the single commands' rule: 3 when a stage had more
failures than `max_failures` allows (checked once the stages have run).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import config_hash, layer_config, read_toml
from pipelines.core.errors import CddriveError, ConfigError
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.core.manifest import read_manifest
from pipelines.evaluate.compare import EVAL_DONE, compare_agents
from pipelines.evaluate.loop import EvalConfig
from pipelines.evaluate.sources import AgentSpec, open_feature_source
from pipelines.features.config import FeatureConfig
from pipelines.features.stage import FeatureStageConfig, cache_features
from pipelines.pdm.stages import MetricCacheStageConfig, cache_metrics
from pipelines.scenes.filters import resolve_split
from pipelines.synth.stage import SynthConfig, generate_world
from pipelines.train.config import split_paths
from pipelines.train.runs import TRAIN_DONE, dump_toml, ensure_run, subprocess_trainer
from vocab.build import BuildVocabConfig, run_build_vocab
from vocab.extract import ExtractConfig, run_extract

from .cmd_build_vocab import render_build_vocab
from .cmd_cache_metrics import render_targets
from .console import RichProgress, err, exit_on_failures, handle_errors, out, print_failures, print_metric_table

STAGES = ("synth", "extract", "build-vocab", "cache-metrics", "cache-features", "train", "eval")
#: the agents the eval stage can run from the pipeline's own outputs
PIPELINE_AGENTS = ("constant-velocity", "human", "pdm-closed", "vocab-oracle")


@dataclass(frozen=True)
class PipelineConfig:
    """out_dir: where everything goes; data_root: an existing data root to use instead of synthesising
    one; vocab_split / targets_split: the splits the vocabulary and the training targets are built on;
    test_split: the held-out split (evaluation; validation while training unless val_split is set);
    val_split: a validation split of training logs (e.g. synth_val of a world with `val_fraction`): its
    targets and feature store are built too, and training validates on it; executor / workers: how
    sharded stages run; benchmark: v1 or v2 targets and evaluation; until: the last stage to run;
    train_launcher: command prefix of the training process (e.g. ["torchrun", "--nproc_per_node", "2"]:
    both cores of a CPU machine, one thread each); eval_agents: the agents of the final table (a run's name =
    the planner it trained, RUN-vocab / RUN-refined its candidate-set variants, or a baseline; the first row is
    the reference of the paired differences); max_failures:
    failed items a stage may have before the exit code is 3 (a count, or a share such as "2%")."""

    out_dir: str = "out/synth"
    data_root: str | None = None
    vocab_split: str = "synth_train"
    targets_split: str = "synth_train"
    test_split: str = "synth_test"
    val_split: str | None = None
    executor: str = "process"
    workers: int = 0
    benchmark: str = "v2"
    until: str = "eval"
    train_launcher: tuple[str, ...] = ()
    eval_agents: tuple[str, ...] = ("cddrive", "constant-velocity", "vocab-oracle")
    max_failures: str = "0"

    def __post_init__(self) -> None:
        if self.until not in STAGES:
            raise ConfigError(f"pipeline.until = {self.until!r}", expected=f"one of {', '.join(STAGES)}")
        if not self.eval_agents:
            raise ConfigError("pipeline.eval_agents is empty", expected="at least one agent, e.g. [\"cddrive\"]")


app = typer.Typer()


def _reuse_world(root: Path, cfg: SynthConfig) -> bool:
    try:
        manifest = read_manifest(root, stage="synth")
    except CddriveError:
        return False
    return manifest.config_hash == config_hash(cfg)


@app.command("pipeline")
@handle_errors(on_interrupt="finished stages, world logs, metric-cache / target / feature shards and the last "
                            "training checkpoint are kept; rerun the same command to resume")
def pipeline(
    config: Path = typer.Option(..., "--config", help="Pipeline TOML ([pipeline], [synth], [extract], [build_vocab], "
                                                      "[cache_metrics], [cache_features], [train], [eval] sections); "
                                                      "see examples/synth_pipeline.toml."),
    out_dir: Optional[Path] = typer.Option(None, "--out", help="Output directory [pipeline.out_dir]."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Parallel workers (0 = one per core)."),
    until: Optional[str] = typer.Option(None, "--until", help=f"Stop after this stage ({', '.join(STAGES)}) "
                                                              "[pipeline.until, else eval]."),
    fresh: bool = typer.Option(False, "--fresh", help="Redo every stage (the world, metric caches, targets, "
                                                      "features, training, evaluations) instead of reusing outputs."),
    max_failures: Optional[str] = typer.Option(None, "--max-failures", help="Failed items a stage may have and "
                                                                            "still exit 0: a count or a share (2%) "
                                                                            "[pipeline.max_failures, else 0]."),
) -> None:
    """Run the chain and print the coverage, upper-bound and evaluation tables (the last with 95% intervals)."""
    toml = read_toml(config)
    pcfg = layer_config(PipelineConfig, toml.get("pipeline"), {"out_dir": str(out_dir) if out_dir else None,
                                                               "workers": workers, "until": until,
                                                               "max_failures": max_failures})
    budget = FailureBudget.parse(pcfg.max_failures)
    checks: list[tuple[int, int, str, list]] = []  # (failed, attempted, what, failures) per stage
    names = {r.name: Path() for r in _runs(toml, config)}
    for a in pcfg.eval_agents:  # refused before anything runs
        _eval_spec(a, names, Path())
    _run_stages(config, toml, pcfg, fresh, checks)
    for n_failed, n_attempted, what, failures in checks:
        exit_on_failures(n_failed, n_attempted, budget, what, failures)


def _run_stages(config: Path, toml: dict, pcfg: PipelineConfig, fresh: bool,
                checks: list[tuple[int, int, str, list]]) -> None:
    """The stages up to `pcfg.until`; appends (failed, attempted, what, failures) of each sharded stage to
    `checks`."""
    executor = ExecutorConfig(kind=pcfg.executor, workers=pcfg.workers)
    base = Path(pcfg.out_dir)
    last = STAGES.index(pcfg.until) + 1
    n = f"/{last}"

    if pcfg.data_root is None:
        scfg = layer_config(SynthConfig, toml.get("synth"))
        root = base / "world"
        if not fresh and _reuse_world(root, scfg):
            err.print(f"[1{n}] synth: reusing the world in {root} (same config)")
        else:
            err.print(f"[1{n}] synth: {scfg.logs} logs x {scfg.frames_per_log} frames -> {root}")
            summary = generate_world(scfg, root, executor, RichProgress("logs"), overwrite=True, resume=not fresh)
            if summary["resumed_logs"]:
                err.print(f"      resumed an interrupted run: {summary['resumed_logs']} logs were already done")
            print_failures(summary["failures"], root / "failures.parquet")
            checks.append((len(summary["failures"]), summary["counts"]["logs"] + len(summary["failures"]),
                           "synthetic logs", list(summary["failures"])))
        maps_root = root / "maps"
    else:
        root = Path(pcfg.data_root)
        maps_root = root / "maps"
        err.print(f"[1{n}] synth: skipped, using data root {root}")
    if last == 1:
        return

    vocab_split = resolve_split(pcfg.vocab_split, root)
    expert = base / "expert" / f"{vocab_split.name}.parquet"
    err.print(f"[2{n}] extract: {vocab_split.name} -> {expert}")
    ecfg = layer_config(ExtractConfig, toml.get("extract"))
    extracted = run_extract(vocab_split, expert, ecfg, executor=executor, progress=RichProgress("logs"))
    print_failures(list(extracted.failures), extracted.failures_path)
    checks.append((len(extracted.failures), extracted.n_scenes + len(extracted.failures), "extracted scenes",
                   list(extracted.failures)))
    out.print(f"expert trajectories: {extracted.n_scenes} scenes from {extracted.n_logs} logs -> {expert}")
    if last == 2:
        return

    bcfg = layer_config(BuildVocabConfig, toml.get("build_vocab"))
    vocab_dir = base / "vocab"
    err.print(f"[3{n}] build-vocab: K = {bcfg.k} -> {vocab_dir}")
    built = run_build_vocab(expert, vocab_dir, bcfg, progress=RichProgress("steps"))
    render_build_vocab(built, bcfg)
    if last == 3:
        return

    mcfg = layer_config(MetricCacheStageConfig, {"benchmark": pcfg.benchmark,
                                                 "vocab_interval_s": built.vocabulary.interval_s},
                        toml.get("cache_metrics"), {"overwrite": True if fresh else None})
    v = mcfg.benchmark
    splits = {"train": resolve_split(pcfg.targets_split, root)}
    if pcfg.val_split:
        splits["val"] = resolve_split(pcfg.val_split, root)
    if last > 4:  # eval runs on (and training validates on, without val_split) the held-out split
        splits["test"] = resolve_split(pcfg.test_split, root)
    targets_dirs, cache_dirs = {}, {}
    for role, split in splits.items():
        suffix = "" if role == "train" else f"_{role}"
        targets_dirs[role], cache_dirs[role] = base / f"targets_{v}{suffix}", base / f"metric_cache_{v}{suffix}"
        err.print(f"[4{n}] cache-metrics ({v}): {split.name} x {built.vocabulary.K} entries -> {targets_dirs[role]}")
        targets = cache_metrics(split, maps_root, cache_dirs[role], built.vocabulary.poses, targets_dirs[role], mcfg,
                                executor=executor, progress=RichProgress(unit="logs"),
                                vocab_source=str(built.vocabulary_path))
        render_targets(targets, split.name, v)
        checks.append((len(targets.failures), targets.n_scenes + len(targets.failures), f"{split.name} metric targets",
                       list(targets.failures)))
    if last == 4:
        return

    fcfg = FeatureStageConfig(features=layer_config(FeatureConfig, toml.get("cache_features")), overwrite=fresh)
    stores = {}
    for role, split in splits.items():
        stores[role] = base / "features" / split.name
        err.print(f"[5{n}] cache-features: {split.name} -> {stores[role]}")
        built_store = cache_features(split, root, maps_root, targets_dirs[role], built.vocabulary.poses, stores[role],
                                     fcfg, executor=executor, progress=RichProgress(unit="logs"),
                                     vocab_interval_s=built.vocabulary.interval_s,
                                     vocab_source=str(built.vocabulary_path))
        print_failures(built_store.failures, built_store.failures_path)
        checks.append((len(built_store.failures), built_store.n_scenes + len(built_store.failures),
                       f"{split.name} feature scenes", list(built_store.failures)))
        out.print(f"feature store: {built_store.n_scenes} scenes ({built_store.n_shards_built} shards built, "
                  f"{built_store.n_shards_reused} reused, cameras {'on' if built_store.cameras else 'off'}) "
                  f"-> {stores[role]}")
    if last == 5:
        return

    runs = _runs(toml, config)
    val_role = "val" if "val" in stores else "test"
    ckpts: dict[str, Path] = {}
    for i, run in enumerate(runs):
        run_dir = base / "runs" / run.name
        section = {k: (str(base / "runs" / v[4:]) if isinstance(v, str) and v.startswith("run:") else v)
                   for k, v in run.train.items()}
        text = dump_toml({"train": {**section, "features": str(stores["train"]), "val_features": str(stores[val_role]),
                                    "vocab": str(built.vocabulary_path), "out": str(run_dir)}})
        launcher = run.launcher if run.launcher is not None else pcfg.train_launcher
        err.print(f"[6{n}] train {i + 1}/{len(runs)} {run.name} ({run.preset}): {stores['train'].name} -> {run_dir}"
                  + (f" (launcher: {' '.join(launcher)})" if launcher else ""))
        if fresh:
            (run_dir / TRAIN_DONE).unlink(missing_ok=True)
        extra = [_store_fingerprint(stores[r]) for r in ("train", val_role)]
        extra += [_run_fingerprint(Path(v)) for v in section.values() if isinstance(v, str) and Path(v) in
                  {base / "runs" / r.name for r in runs[:i]}]
        ckpt, trained = ensure_run(run_dir, text, run.preset, subprocess_trainer(launcher), key_extra=extra)
        if not trained:
            out.print(f"training: reusing the finished run in {run_dir} (same config and data)")
        out.print(f"checkpoint: {ckpt}")
        ckpts[run.name] = ckpt
    if last == 6:
        return

    ecfg_eval = layer_config(EvalConfig, {"benchmark": v}, toml.get("eval"))
    specs = [_eval_spec(a, ckpts, targets_dirs["test"]) for a in pcfg.eval_agents]
    eval_dir = base / "eval"
    if fresh:
        for a in pcfg.eval_agents:
            (eval_dir / a / EVAL_DONE).unlink(missing_ok=True)
    err.print(f"[7{n}] eval ({v}): {', '.join(pcfg.eval_agents)} on {splits['test'].name} -> {eval_dir}")
    result = compare_agents(specs, splits["test"], maps_root, cache_dirs["test"], eval_dir, ecfg_eval,
                            features=lambda: open_feature_source(stores["test"]),
                            features_path=str(stores["test"]), vocabulary=built.vocabulary.poses,
                            executor=executor, progress=RichProgress(unit="scenes"))
    print_metric_table(result.table, full_table=result.paths[1])
    if result.reused:
        out.print(f"reused finished evaluations: {', '.join(result.reused)}")
    out.print(f"table: {result.paths[1]} (also .csv, .tex); per-agent outputs under {eval_dir}")


@dataclass(frozen=True)
class PipelineRun:
    """One training run of the pipeline ([[runs]], trained in order): name (its directory <out>/runs/<name>
    and its eval agent name), preset, train (the `cddrive train` [train] keys, [train.model] as `model`; a
    value "run:NAME" is the directory of an earlier run, e.g. init_perception = "run:transfuser"), launcher
    (None: [pipeline] train_launcher)."""

    name: str
    preset: str = "synth-small"
    train: dict = field(default_factory=dict)
    launcher: tuple[str, ...] | None = None


def _runs(toml: dict, config: Path) -> list[PipelineRun]:
    """[[runs]] of the TOML, else the one run of its [train] section (named cddrive)."""
    entries = toml.get("runs")
    if entries is None:
        files, section = split_paths(toml.get("train", {}))
        entries = [{"name": "cddrive", "preset": str(section.pop("preset", "synth-small")), "train": section}]
    runs = []
    for e in entries:
        run = layer_config(PipelineRun, e)
        files, _ = split_paths(run.train)
        if files:
            raise ConfigError(f"run {run.name} of {config} names {sorted(files)}",
                              fix="leave them out: the pipeline trains on its own feature stores into <out>/runs/NAME")
        names = [r.name for r in runs]
        for v in run.train.values():
            if isinstance(v, str) and v.startswith("run:") and v[4:] not in names:
                raise ConfigError(f"run {run.name} of {config} refers to {v!r}",
                                  expected=f"an earlier run of [[runs]] ({', '.join(names) or 'none'})",
                                  fix="list the run it starts from before it")
        if run.name in names:
            raise ConfigError(f"two runs named {run.name!r} in {config}", fix="give every [[runs]] entry its own name")
        runs.append(run)
    return runs


def _eval_spec(agent: str, ckpts: dict[str, Path], test_targets: Path) -> AgentSpec:
    """An eval agent of [pipeline] eval_agents: a run's name (its checkpoint), NAME-vocab / NAME-refined (a
    CdDrive run with that candidate set), or a baseline."""
    if agent in ckpts:
        return AgentSpec(checkpoint=str(ckpts[agent]), name=agent)
    for cset in ("vocab", "refined"):
        if agent.endswith(f"-{cset}") and agent[:-len(cset) - 1] in ckpts:
            return AgentSpec(checkpoint=str(ckpts[agent[:-len(cset) - 1]]), name=agent, candidate_set=cset)
    if agent not in PIPELINE_AGENTS:
        raise ConfigError(f"pipeline.eval_agents holds {agent!r}",
                          expected=f"a run name ({', '.join(ckpts)}), RUN-vocab / RUN-refined, or one of "
                                   f"{', '.join(PIPELINE_AGENTS)}")
    return AgentSpec(agent=agent, targets=str(test_targets) if agent == "vocab-oracle" else None)


def _run_fingerprint(run_dir: Path) -> str:
    """What identifies a finished run another run starts from (its checkpoint's bytes)."""
    import hashlib
    return hashlib.sha256((run_dir / "last.pt").read_bytes()).hexdigest()[:16]


def _store_fingerprint(store: Path) -> dict:
    """What identifies a feature store's content (config, dimensions, counts; not its write time)."""
    m = read_manifest(store)
    return {"config": m.config_hash, "dims": m.dims, "counts": m.counts}
