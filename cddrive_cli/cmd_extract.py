"""`cddrive extract`: expert (human) future trajectories of a split -> Parquet (vocab.extract)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.core.failures import FailureBudget
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths
from vocab.extract import ExtractConfig, run_extract

from . import options as opt
from .console import RichProgress, exit_on_failures, handle_errors, print_failures, print_path, render_table

app = typer.Typer()


@app.command("extract")
@handle_errors(on_interrupt="nothing was written (the output is assembled at the end); rerun to start again")
def extract(
    split: Optional[str] = opt.SPLIT,
    out_path: Path = typer.Option(..., "--out", help="x.parquet (one file) or a directory (shard files)."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    num_poses: Optional[int] = typer.Option(None, "--num-poses", help="Future poses per scene [8]."),
    skip_bad: Optional[bool] = typer.Option(None, "--skip-bad/--fail-fast",
                                            help="Record bad logs/scenes in the failures file and go on."),
    shard_rows: Optional[int] = typer.Option(None, "--shard-rows", help="Rows per shard file (directory output)."),
    max_failures: str = opt.MAX_FAILURES,
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    threads_per_worker: int = opt.THREADS_PER_WORKER,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file; its [extract] section sets defaults."),
) -> None:
    """Write one row per scene token: 8 future poses in the current rear-axle frame, history, ego state."""
    budget = FailureBudget.parse(max_failures)
    toml = read_toml(config).get("extract", {}) if config else {}
    cfg = layer_config(ExtractConfig, toml, {"num_poses": num_poses, "skip_bad": skip_bad, "shard_rows": shard_rows})
    paths = DataPaths.resolve(data_root, None, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    result = run_extract(resolved, out_path, cfg,
                         executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                                 max_retries=ray_max_retries, threads_per_worker=threads_per_worker),
                         progress=RichProgress(unit="logs"))
    rows = [("scenes", result.n_scenes), ("logs", result.n_logs), ("failures", len(result.failures))]
    rows += [(f"command {name}", count) for name, count in result.command_counts.items()]
    rows += [("seconds", round(result.elapsed_s, 2)),
             ("scenes / s", round(result.n_scenes / max(result.elapsed_s, 1e-9), 1))]
    render_table(f"extract {resolved.name}", ["", "value"], rows)
    print_failures(result.failures, result.failures_path)
    print_path("trajectories", result.out)
    print_path("manifest", result.manifest_path)
    exit_on_failures(len(result.failures), result.n_scenes + len(result.failures), budget, "scenes or logs",
                     failures=result.failures)
