"""`cddrive cache-features`: the planner's inputs and targets of every scene -> a sharded feature store."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from pipelines.core.config import layer_config, read_toml
from pipelines.core.executors import ExecutorConfig
from pipelines.features.config import FeatureConfig
from pipelines.features.stage import FeatureStageConfig, cache_features
from pipelines.scenes.filters import resolve_split
from pipelines.scenes.paths import DataPaths
from vocab.vocabulary import load_vocabulary

from . import options as opt
from .console import RichProgress, handle_errors, out, print_failures, render_table

app = typer.Typer()


@app.command("cache-features")
@handle_errors
def cache_features_cmd(
    split: str = opt.SPLIT,
    vocab: Path = typer.Option(..., "--vocab", help="Vocabulary .npy (K, n, 3) that the targets were made from."),
    targets: Path = typer.Option(..., "--targets", help="A `cddrive cache-metrics` output (targets/, manifest)."),
    out_dir: Path = typer.Option(..., "--out", help="Feature store directory."),
    cameras: Optional[str] = typer.Option(None, "--cameras",
                                          help="auto (on if every log has images, off with a notice if none has), "
                                               "on or off [auto]."),
    camera_format: Optional[str] = typer.Option(None, "--camera-format",
                                                help="raw (uint8, exact) or jpeg (re-encoded, lossy) [raw]."),
    skip_missing: bool = typer.Option(False, "--skip-missing",
                                      help="Record scenes with missing/bad sensor files (left out) or without "
                                           "targets (kept, pdm_valid = False) and go on."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Rebuild finished shards (and a store built "
                                                              "with another config)."),
    data_root: Optional[Path] = opt.DATA_ROOT,
    maps_root: Optional[Path] = opt.MAPS_ROOT,
    splits_dir: Optional[Path] = opt.SPLITS_DIR,
    scene_filter: Optional[Path] = opt.SCENE_FILTER,
    data_split: Optional[str] = opt.DATA_SPLIT,
    vocab_interval: Optional[float] = typer.Option(None, "--vocab-interval",
                                                   help="Seconds between poses [the vocabulary manifest's, else 0.5]."),
    executor: str = opt.EXECUTOR,
    workers: int = opt.WORKERS,
    ray_address: Optional[str] = opt.RAY_ADDRESS,
    ray_max_retries: int = opt.RAY_MAX_RETRIES,
    config: Optional[Path] = typer.Option(None, "--config",
                                          help="TOML file; its [cache_features] section sets FeatureConfig keys."),
) -> None:
    """Build or complete the feature store; print scenes, shards, bytes per scene, seconds and what was skipped."""
    toml = read_toml(config).get("cache_features", {}) if config else {}
    features = layer_config(FeatureConfig, toml, {"cameras": cameras, "camera_format": camera_format})
    cfg = FeatureStageConfig(features=features, overwrite=overwrite, skip_missing=skip_missing)
    vocabulary = load_vocabulary(vocab, interval_s=vocab_interval)
    paths = DataPaths.resolve(data_root, maps_root, splits_dir)
    resolved = resolve_split(split, paths.data_root, paths.splits_dir, scene_filter_path=scene_filter,
                             data_split=data_split)
    result = cache_features(resolved, paths.data_root, paths.maps_root, targets, vocabulary.poses, out_dir, cfg,
                            executor=ExecutorConfig(kind=executor, workers=workers, ray_address=ray_address,
                                                    max_retries=ray_max_retries),
                            progress=RichProgress(unit="logs"), vocab_interval_s=vocabulary.interval_s,
                            vocab_source=str(vocabulary.path))
    rows = [("scenes in the store", result.n_scenes), ("scenes built now", result.built_scenes),
            ("shards built", result.n_shards_built), ("shards reused", result.n_shards_reused),
            ("bytes / scene", round(result.bytes_per_scene)), ("store MB", round(result.store_bytes / 1e6, 2)),
            ("cameras", "on" if result.cameras else "off"), ("seconds", round(result.elapsed_s, 2)),
            ("scenes / s (built)", round(result.built_scenes / max(result.build_s, 1e-9), 1))]
    rows += [(f"skipped: {reason}", n) for reason, n in sorted(result.skipped_by_reason().items())]
    render_table(f"cache-features {resolved.name}", ["", "value"], rows,
                 csv_path=result.out_dir / "summary.csv", markdown_path=result.out_dir / "summary.md")
    print_failures(result.failures, result.failures_path)
    out.print(f"feature store: {result.out_dir}")
    out.print(f"manifest: {result.manifest_path}")
