"""`cddrive score`: score trajectories from a file on a split (NAVSIM PDMS v1 / EPDMS v2)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.pdm.stages import ScoreConfig, score_file
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths

from . import options as opt
from .console import RichProgress, handle_errors, out, print_failures, render_table

app = typer.Typer()


@app.command("score")
@handle_errors
def score_cmd(
    split: str = opt.SPLIT,
    trajectories: Path = typer.Option(..., "--trajectories", help="Parquet (token, candidate, poses) or .npy (K, n, 3)."),
    out_path: Path = typer.Option(..., "--out", help="Per-candidate sub-scores (.parquet)."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Metric cache directory [<out dir>/metric_cache]."),
    benchmark: Optional[str] = typer.Option(None, "--benchmark", help="v1 (PDMS) or v2 (EPDMS) [v2]."),
    interval: Optional[float] = typer.Option(None, "--interval", help="Seconds between input poses [0.5]."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    fail_fast: Optional[bool] = typer.Option(None, "--fail-fast", help="Stop at the first failed scene."),
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [score] section sets defaults."),
) -> None:
    """Write per-candidate sub-scores and print the mean of each sub-score and of the score."""
    toml = read_toml(config).get("score", {}) if config else {}
    cfg = layer_config(ScoreConfig, toml, {"benchmark": benchmark, "interval_s": interval, "fail_fast": fail_fast})
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    cache_dir = cache_dir or out_path.parent / "metric_cache"
    result = score_file(resolved, paths.maps_root, cache_dir, trajectories, out_path, cfg,
                        executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address),
                        progress=RichProgress(unit="scenes"))
    render_table(f"{cfg.benchmark} scores on {resolved.name}: {result.n_scenes} scenes, {result.n_rows} rows",
                 ["sub-score", "mean"], list(result.means.items()))
    print_failures(result.failures, result.failures_path)
    out.print(f"scores: {result.out_path}  ({result.elapsed_s:.1f} s)")
