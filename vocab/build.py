"""Stage `cddrive build-vocab`: expert-trajectory table -> vocabulary + coverage report.

Reads the table written by `cddrive extract` (checking its manifest), clusters the future trajectories
with `vocab.kmeans` (WoTE's recipe by default, navsim-data.md 6.1), and writes into the output directory

    vocabulary.npy    (K, n, 3) float32, WoTE's layout
    vocabulary.json   its manifest (source, K, sampling, seed, algorithm, heading_weight, inertia, n_trajectories)
    coverage.csv      min-ADE / min-FDE statistics overall and per driving command (`vocab.coverage`)
    vocabulary.png    the entries drawn top-down (`vocab.plot`, matplotlib)
    manifest.json     the stage manifest (config, hash, inputs, dims K, num_poses, interval_s)

`run_coverage` does the coverage part alone, for any vocabulary file (ours, WoTE's or DiffusionDrive's).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from pipelines.core.errors import ConfigError, ManifestMismatchError, MissingDataError
from pipelines.core.manifest import write_manifest
from pipelines.core.progress import NullProgress, Progress

from .coverage import CoverageRow, coverage_rows, nearest_entries, write_coverage_csv
from .extract import read_extract_manifest
from .kmeans import ALGORITHMS, KMeansConfig, fit_kmeans
from .plot import write_vocabulary_png
from .trajectories import ExpertTrajectories, read_trajectories, table_files
from .vocabulary import VOCAB_NAME, Vocabulary, VocabularyManifest, load_vocabulary, save_vocabulary

logger = logging.getLogger(__name__)

STAGE = "build-vocab"
COVERAGE_NAME = "coverage.csv"
PNG_NAME = "vocabulary.png"


@dataclass(frozen=True)
class BuildVocabConfig:
    """Settings of `cddrive build-vocab` (the K-means fields are `vocab.kmeans.KMeansConfig`'s).

    draw_png: write vocabulary.png. png_width_px / png_height_px: its size.
    """

    k: int = 256
    algorithm: str = "minibatch"
    seed: int = 0
    n_init: int | None = None
    batch_size: int = 1000
    max_iter: int | None = None
    heading_weight: float = 1.0
    draw_png: bool = True
    png_width_px: int = 720
    png_height_px: int = 900

    def __post_init__(self) -> None:
        self.kmeans()  # validates the K-means fields
        if self.png_width_px < 64 or self.png_height_px < 64:
            raise ConfigError(f"PNG size {self.png_width_px} x {self.png_height_px} px", expected=">= 64 x 64 px")

    def kmeans(self) -> KMeansConfig:
        return KMeansConfig(k=self.k, algorithm=self.algorithm, seed=self.seed, n_init=self.n_init,
                            batch_size=self.batch_size, max_iter=self.max_iter, heading_weight=self.heading_weight)


@dataclass(frozen=True)
class BuildVocabResult:
    """What the stage wrote and measured."""

    out_dir: Path
    vocabulary_path: Path
    vocabulary: Vocabulary
    coverage: tuple[CoverageRow, ...]
    coverage_path: Path
    png_path: Path | None
    manifest_path: Path | None
    n_trajectories: int
    inertia: float | None
    fit_s: float
    elapsed_s: float


def load_table(trajectories: str | Path) -> tuple[ExpertTrajectories, dict]:
    """Read an extract output, checking its manifest when there is one; returns (table, input record)."""
    path = Path(trajectories)
    table_files(path)  # a clear error when the table does not exist
    try:
        manifest = read_extract_manifest(path)
    except MissingDataError:
        manifest = None
        logger.warning("no extract manifest next to %s; relying on the Parquet schema metadata", path)
    table = read_trajectories(path)
    record = {"trajectories": str(path)}
    if manifest is not None:
        want = {"num_poses": table.num_poses, "interval_s": table.interval_s}
        for key, value in want.items():
            if key in manifest.dims and manifest.dims[key] != value:
                raise ManifestMismatchError(f"{path}: manifest says {key} = {manifest.dims[key]!r}, the data {value!r}",
                                            fix="re-run `cddrive extract`; the table and its manifest disagree")
        record.update({"extract_config_hash": manifest.config_hash, "split": manifest.inputs.get("split")})
    return table, record


def run_coverage(table: ExpertTrajectories, vocabulary: Vocabulary, out_dir: str | Path, *,
                 draw_png: bool = True, png_size_px: tuple[int, int] = (720, 900)
                 ) -> tuple[list[CoverageRow], Path, Path | None]:
    """Coverage of a vocabulary over expert trajectories; writes coverage.csv (and vocabulary.png).

    Raises:
        ManifestMismatchError: different number of poses or pose interval.
    """
    out_dir = Path(out_dir)
    if abs(vocabulary.interval_s - table.interval_s) > 1e-9:
        raise ManifestMismatchError(f"vocabulary poses are {vocabulary.interval_s} s apart, the trajectories "
                                    f"{table.interval_s} s", expected="the same pose interval",
                                    fix="extract with the vocabulary's sampling, or rebuild the vocabulary")
    nearest = nearest_entries(table.future, vocabulary.poses)
    rows = coverage_rows(nearest, table.driving_command)
    csv_path = write_coverage_csv(out_dir / COVERAGE_NAME, rows)
    png_path = None
    if draw_png:
        png_path = write_vocabulary_png(out_dir / PNG_NAME, vocabulary.poses, width_px=png_size_px[0],
                                        height_px=png_size_px[1], title=f"K = {vocabulary.K}")
    return rows, csv_path, png_path


def run_build_vocab(trajectories: str | Path, out_dir: str | Path, config: BuildVocabConfig = BuildVocabConfig(),
                    *, progress: Progress | None = None) -> BuildVocabResult:
    """Build a vocabulary from an extract output and report its coverage.

    Args:
        trajectories: the `cddrive extract` output (a .parquet file or a shard directory).
        out_dir: where to write (see the module docstring); created if needed.
        config: the settings.
        progress: 3 steps (read, cluster, report).
    Raises:
        ConfigError: K larger than the number of trajectories (the message says how to fix it).
        MissingDataError / DataFormatError / InvalidTrajectoryError / ManifestMismatchError: bad input.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    progress = progress or NullProgress()
    if config.algorithm not in ALGORITHMS:
        raise ConfigError(f"algorithm {config.algorithm!r}", expected=f"one of {ALGORITHMS}")
    progress.start(3, "build-vocab", unit="steps")
    try:
        table, record = load_table(trajectories)
        progress.advance()
        if config.k > len(table):
            raise ConfigError(f"K = {config.k} vocabulary entries requested but {trajectories} holds only "
                              f"{len(table)} trajectories", expected=f"K <= {len(table)}",
                              fix=f"pass --k {len(table)} or less, or extract more scenes (a larger split)")
        fit = fit_kmeans(table.future, config.kmeans())
        progress.advance()
        manifest = VocabularyManifest(
            source=str(trajectories), K=config.k, num_poses=table.num_poses, interval_s=table.interval_s,
            seed=config.seed, algorithm=config.algorithm, heading_weight=config.heading_weight,
            inertia=fit.inertia, n_trajectories=len(table),
            extra={"n_init": config.n_init if config.n_init is not None else "auto",
                   "batch_size": config.batch_size if config.algorithm == "minibatch" else None,
                   "split": record.get("split")})
        vocab_path, _ = save_vocabulary(out_dir / VOCAB_NAME, fit.centers, manifest)
        vocabulary = load_vocabulary(vocab_path)
        rows, csv_path, png_path = run_coverage(table, vocabulary, out_dir, draw_png=config.draw_png,
                                                png_size_px=(config.png_width_px, config.png_height_px))
        progress.advance()
    finally:
        progress.stop()
    manifest_path = write_manifest(out_dir, STAGE, config, inputs=record,
                                   dims={"K": config.k, "num_poses": table.num_poses, "interval_s": table.interval_s},
                                   counts={"trajectories": len(table), "fit_s": round(fit.elapsed_s, 3),
                                           "inertia": fit.inertia})
    elapsed = time.perf_counter() - t0
    return BuildVocabResult(out_dir=out_dir, vocabulary_path=vocab_path, vocabulary=vocabulary, coverage=tuple(rows),
                            coverage_path=csv_path, png_path=png_path, manifest_path=manifest_path,
                            n_trajectories=len(table), inertia=fit.inertia, fit_s=fit.elapsed_s, elapsed_s=elapsed)


def run_evaluate_vocab(trajectories: str | Path, vocabulary_path: str | Path, out_dir: str | Path, *,
                       draw_png: bool = True) -> BuildVocabResult:
    """Coverage of an existing vocabulary file (ours, WoTE's (K, 8, 3) or DiffusionDrive's (K, 8, 2))."""
    t0 = time.perf_counter()
    table, _ = load_table(trajectories)
    vocabulary = load_vocabulary(vocabulary_path)
    rows, csv_path, png_path = run_coverage(table, vocabulary, out_dir, draw_png=draw_png)
    return BuildVocabResult(out_dir=Path(out_dir), vocabulary_path=vocabulary.path or Path(vocabulary_path),
                            vocabulary=vocabulary, coverage=tuple(rows), coverage_path=csv_path, png_path=png_path,
                            manifest_path=None, n_trajectories=len(table), inertia=None, fit_s=0.0,
                            elapsed_s=time.perf_counter() - t0)


__all__ = ["BuildVocabConfig", "BuildVocabResult", "run_build_vocab", "run_coverage", "run_evaluate_vocab",
           "load_table", "STAGE", "COVERAGE_NAME", "PNG_NAME"]
