"""`cddrive cache-metrics`: build (or reuse) a split's metric cache and score a vocabulary in every scene."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.pdm.stages import MetricCacheStageConfig, cache_metrics, default_cache_dir
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths
from vocab.vocabulary import load_vocabulary

from . import options as opt
from .console import RichProgress, exit_on_failures, handle_errors, out, print_failures, print_path, render_table

app = typer.Typer()
INTERRUPT_NOTE = "finished metric-cache shards and target files are kept; rerun the same command to resume"


@app.command("cache-metrics")
@handle_errors(on_interrupt=INTERRUPT_NOTE)
def cache_metrics_cmd(
    split: Optional[str] = opt.SPLIT,
    vocab: Path = typer.Option(..., "--vocab", help="Vocabulary .npy of shape (K, n, 3) or (K, n, 2), local poses."),
    out_dir: Path = typer.Option(..., "--out", help="Output directory for targets/, human/, summary.json."),
    cache_dir: Optional[Path] = opt.CACHE_DIR,
    benchmark: Optional[str] = typer.Option(None, "--benchmark", help="v1 (PDMS) or v2 (EPDMS) [v2]."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    vocab_interval: Optional[float] = typer.Option(None, "--vocab-interval",
                                                   help="Seconds between poses [the vocabulary manifest's, else 0.5]."),
    allow_short: Optional[bool] = typer.Option(None, "--allow-short",
                                               help="Score a vocabulary covering less than NAVSIM's 4 s horizon."),
    overwrite: Optional[bool] = typer.Option(None, "--overwrite", help="Redo finished shards."),
    fail_fast: Optional[bool] = typer.Option(None, "--fail-fast", help="Stop at the first failed scene."),
    max_failures: str = opt.MAX_FAILURES,
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    threads_per_worker: int = opt.THREADS_PER_WORKER,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [cache_metrics] section sets defaults."),
) -> None:
    """Score every vocabulary entry in every scene; print the vocabulary's upper bound and mean sub-scores."""
    budget = FailureBudget.parse(max_failures)
    toml = read_toml(config).get("cache_metrics", {}) if config else {}
    vocabulary = load_vocabulary(vocab, interval_s=vocab_interval)
    cfg = layer_config(MetricCacheStageConfig, {"vocab_interval_s": vocabulary.interval_s}, toml,
                       {"benchmark": benchmark, "overwrite": overwrite, "fail_fast": fail_fast,
                        "vocab_interval_s": vocab_interval, "allow_short": allow_short})
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    cache_dir = cache_dir or default_cache_dir(resolved, paths.maps_root, cfg)
    result = cache_metrics(resolved, paths.maps_root, cache_dir, vocabulary.poses, out_dir, cfg,
                           executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                                   max_retries=ray_max_retries, threads_per_worker=threads_per_worker),
                           progress=RichProgress(unit="logs"), vocab_source=str(vocabulary.path))
    render_targets(result, resolved.name, cfg.benchmark)
    exit_on_failures(len(result.failures), result.n_scenes + len(result.failures), budget, failures=result.failures)


def render_targets(result, split_name: str, benchmark: str) -> None:
    """Print the vocabulary upper-bound table of a cache-metrics run (shared with `cddrive pipeline`)."""
    rows = [(name, result.oracle_subscores.get(name), mean) for name, mean in result.mean_subscores.items()]
    render_table(f"vocabulary of {result.vocab_size} on {split_name} ({benchmark}), {result.n_scenes} scenes",
                 ["sub-score", "best entry (oracle)", "mean over entries"], rows,
                 csv_path=result.out_dir / "upper_bound.csv", markdown_path=result.out_dir / "upper_bound.md")
    if result.upper_bound is not None:
        out.print(f"upper bound (mean over scenes of the best entry's score): {result.upper_bound:.4f}")
    out.print(f"metric cache: {result.cache.n_scenes} scenes built, {result.cache.n_skipped_logs} logs reused "
              f"({result.cache.elapsed_s:.1f} s); total {result.elapsed_s:.1f} s")
    print_path("metric cache", result.cache.cache_dir)
    print_failures(result.failures, result.failures_path)
    print_path("targets", result.out_dir / "targets")
    print_path("manifest", result.manifest_path)
