"""`cddrive score`: score trajectories from a file on a split (NAVSIM PDMS v1 / EPDMS v2)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.pdm.stages import ScoreConfig, score_file
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths

from . import options as opt
from .console import RichProgress, exit_on_failures, handle_errors, print_failures, print_path, render_table

app = typer.Typer()


@app.command("score")
@handle_errors(on_interrupt="finished metric-cache shards are kept (a rerun reuses them); no scores were written")
def score_cmd(
    split: Optional[str] = opt.SPLIT,
    trajectories: Path = typer.Option(..., "--trajectories", help="Parquet (token, candidate, poses) or .npy "
                                                                  "(K, n, 3) or (K, n, 2) applied to every scene."),
    out_path: Path = typer.Option(..., "--out", help="Per-candidate sub-scores (.parquet)."),
    cache_dir: Optional[Path] = opt.CACHE_DIR,
    benchmark: Optional[str] = typer.Option(None, "--benchmark", help="v1 (PDMS) or v2 (EPDMS) [v2]."),
    interval: Optional[float] = typer.Option(None, "--interval", help="Seconds between input poses [0.5]."),
    allow_short: Optional[bool] = typer.Option(None, "--allow-short",
                                               help="Score trajectories covering less than NAVSIM's 4 s horizon."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    fail_fast: Optional[bool] = typer.Option(None, "--fail-fast", help="Stop at the first failed scene."),
    max_failures: str = opt.MAX_FAILURES,
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    threads_per_worker: int = opt.THREADS_PER_WORKER,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [score] section sets defaults."),
) -> None:
    """Write per-candidate sub-scores and print the mean of each sub-score and of the score."""
    budget = FailureBudget.parse(max_failures)
    toml = read_toml(config).get("score", {}) if config else {}
    cfg = layer_config(ScoreConfig, toml, {"benchmark": benchmark, "interval_s": interval, "fail_fast": fail_fast,
                                           "allow_short": allow_short})
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    result = score_file(resolved, paths.maps_root, cache_dir, trajectories, out_path, cfg,
                        executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                                max_retries=ray_max_retries, threads_per_worker=threads_per_worker),
                        progress=RichProgress(unit="scenes"))
    rows = [(name, mean, result.scenes_per_mean.get(name, result.n_scenes)) for name, mean in result.means.items()]
    render_table(f"{cfg.benchmark} scores on {resolved.name}: {result.n_scenes} scenes, {result.n_rows} rows",
                 ["sub-score", "mean", "scenes"], rows)
    print_failures(result.failures, result.failures_path)
    print_path("metric cache", result.cache_dir)
    print_path(f"scores ({result.elapsed_s:.1f} s)", result.out_path)
    exit_on_failures(len(result.failures), result.n_scenes + len(result.failures), budget, failures=result.failures)
