"""`cddrive ablate`: train the missing ablation runs, evaluate every row, write the paper's Tables 3-5 and ADE."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import read_toml
from pipelines.core.errors import ConfigError
from pipelines.core.executors import ExecutorConfig
from pipelines.evaluate.ablate import ablate_config, run_ablate
from pipelines.pdm.stages import MetricCacheStageConfig, default_cache_dir
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths
from vocab.vocabulary import load_vocabulary

from . import options as opt
from .console import RichProgress, handle_errors, out, print_metric_table

app = typer.Typer()


@app.command("ablate")
@handle_errors
def ablate_cmd(
    config: Path = typer.Option(..., "--config", help="Ablation TOML ([ablate], [[ablate.runs]], [[ablate.extra]])."),
    out_dir: Path = typer.Option(..., "--out", help="Output directory (runs/, evals/, tables/, ablations.md)."),
    benchmark: Optional[str] = typer.Option(None, "--benchmark", help="v1 or v2 [the file's, else v1]."),
    device: Optional[str] = typer.Option(None, "--device", help="Evaluation device: cpu, cuda or auto."),
    cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Metric cache of the evaluated split [the "
                                                                            "one every command shares]."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
) -> None:
    """Train what is missing (resumable), evaluate each table row, print and write the tables."""
    section = read_toml(config).get("ablate")
    if section is None:
        raise ConfigError(f"{config} has no [ablate] section", fix="see examples/ablations_synth.toml")
    cfg = ablate_config(section, {"benchmark": benchmark, "device": device})
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    split = resolve_split(cfg.split, paths.data_root, paths.splits_dir)
    vocabulary = load_vocabulary(cfg.vocab).poses if cfg.vocab else None
    cache_dir = cache_dir or default_cache_dir(split, paths.maps_root, MetricCacheStageConfig(cfg.benchmark))
    result = run_ablate(cfg, split, paths.maps_root, out_dir, vocabulary=vocabulary, cache_dir=cache_dir,
                        executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                                max_retries=ray_max_retries),
                        progress=RichProgress(unit="scenes"))
    for name, table in result.tables.items():
        print_metric_table(table, full_table=result.paths.get(name))
    for m in result.missing_tables:
        out.print(f"[yellow]left out[/]: {m}")
    out.print(f"trained {len(result.trained)}, evaluated {len(result.evaluated)}, reused {len(result.skipped)}")
    out.print(f"tables: {out_dir / 'tables'}  (all in {result.paths['ablations']})")
