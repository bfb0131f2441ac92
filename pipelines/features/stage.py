"""The stage behind `cddrive cache-features`: every scene of a split -> its planner inputs and targets.

Work is sharded by log (one task per log, `pipelines.core.executors`); each log's rows are written as one
shard atomically (store.py); a rerun skips logs whose shard exists unless `overwrite`. The store's manifest
records the feature config (and its hash), the vocabulary hash, the targets' manifest and the resolved camera
mode; a store built with anything else is refused before any work. PDM targets come from a `cache-metrics`
output (`targets/<log>.parquet`, one row per (token, vocab_index)); its vocabulary hash must equal the one
given here.

Bad input: a missing or truncated PCD or camera image, or a token without targets, stops the run with a typed
error naming the file or token (the shards already finished are kept, the failing log's is not written);
with `skip_missing` the scene is recorded in `failures.parquet` and left out (sensor input), or kept with
`pdm_valid = False` (no targets), and the run goes on.
"""
from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from pipelines.core.config import config_hash
from pipelines.core.errors import (CddriveError, ConfigError, DataFormatError, EmptySelectionError,
                                   ManifestMismatchError, MissingDataError)
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import FAILURES_NAME, Failure, read_failures, write_failures
from pipelines.core.manifest import read_manifest, write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.pdm.config import TARGET_SUBSCORES
from pipelines.pdm.stages import TARGETS_DIR, TARGETS_STAGE, check_pose_array, vocabulary_hash
from pipelines.scenes.filters import SceneFilter, Split, log_windows, max_scene_tokens

from .config import FeatureConfig
from .store import (FORMAT, SHARD_SUFFIX, SHARDS_DIR, STAGE, CellCodec, schema, shard_done, shard_path, shard_rows,
                    write_shard)

log = logging.getLogger(__name__)

MISSING_TARGETS = "MissingTargets"


@dataclass(frozen=True)
class FeatureStageConfig:
    """features: what the store holds (hashed into its manifest); overwrite: rebuild finished shards;
    skip_missing: record bad scenes (missing sensor files, no targets) and go on instead of stopping."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    overwrite: bool = False
    skip_missing: bool = False


@dataclass(frozen=True)
class TargetsInfo:
    """What a `cache-metrics` output holds: its directory, benchmark version, K, n, interval, vocabulary
    hash, the PDM columns stored (in order) and its manifest."""

    directory: Path
    benchmark: str
    num_entries: int
    metric_names: tuple[str, ...]
    vocab_sha256: str
    manifest: dict[str, Any]


def read_targets_info(targets_dir: str | Path, vocab_sha256: str, num_entries: int) -> TargetsInfo:
    """Open a cache-metrics output and check it was made from this vocabulary.

    Raises:
        MissingDataError: no manifest / no target files; ManifestMismatchError: another vocabulary.
    """
    targets_dir = Path(targets_dir)
    manifest = read_manifest(targets_dir, stage=TARGETS_STAGE)
    have = manifest.dims.get("vocab_sha256")
    if have != vocab_sha256 or manifest.dims.get("K") != num_entries:
        raise ManifestMismatchError(
            f"targets {targets_dir} were made from vocabulary {have} (K = {manifest.dims.get('K')})",
            expected=f"targets of the vocabulary given here ({vocab_sha256}, K = {num_entries})",
            fix="pass the --vocab that `cddrive cache-metrics` used, or rerun cache-metrics with this vocabulary")
    benchmark = str(manifest.dims.get("benchmark"))
    if benchmark not in TARGET_SUBSCORES:
        raise DataFormatError(f"targets {targets_dir} record benchmark {benchmark!r}", expected="v1 or v2")
    names = TARGET_SUBSCORES[benchmark]  # the sub-scores only (not progress_m, score, the unstable bitmask ...)
    files = sorted((targets_dir / TARGETS_DIR).glob("*.parquet"))
    cols = next((pq.read_schema(f).names for f in files if pq.read_metadata(f).num_rows), None)
    if cols is None:
        raise MissingDataError(f"no target rows under {targets_dir / TARGETS_DIR}",
                               fix="run `cddrive cache-metrics` on this split first")
    if not set(names) <= set(cols):
        raise DataFormatError(f"targets {targets_dir} have columns {cols}",
                              expected=f"the {benchmark} sub-scores {list(names)}",
                              fix="rerun `cddrive cache-metrics --overwrite` with this cddrive")
    dims = dict(manifest.dims)
    return TargetsInfo(targets_dir, benchmark, num_entries, names, vocab_sha256,
                       {"stage": manifest.stage, "config_hash": manifest.config_hash, "dims": dims,
                        "counts": manifest.counts})


def _targets_of_log(path: Path, names: tuple[str, ...], k: int) -> dict[str, np.ndarray]:
    """token -> (K, M) float32 targets of one log file (rows sorted by vocab_index; every index once)."""
    if not path.is_file():
        return {}
    table = pq.read_table(path)
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise DataFormatError(f"targets {path} lack columns {missing}",
                              expected=f"the columns of the other target files: {list(names)}",
                              fix="rerun `cddrive cache-metrics --overwrite` into one directory")
    tokens = np.asarray(table.column("token").to_pylist(), dtype=object)
    index = table.column("vocab_index").to_numpy()
    values = np.stack([table.column(n).to_numpy(zero_copy_only=False).astype(np.float64) for n in names], axis=1)
    order = np.lexsort((index, tokens))
    tokens, index, values = tokens[order], index[order], values[order]
    out: dict[str, np.ndarray] = {}
    bounds = np.flatnonzero(np.r_[True, tokens[1:] != tokens[:-1], True])
    for a, b in zip(bounds[:-1], bounds[1:]):
        tok = str(tokens[a])
        if b - a != k or not np.array_equal(index[a:b], np.arange(k)):
            raise DataFormatError(f"targets {path} hold {b - a} rows for scene {tok}",
                                  expected=f"one row per vocabulary index 0..{k - 1}",
                                  fix="rerun `cddrive cache-metrics --overwrite` for this log")
        if not np.all(np.isfinite(values[a:b])):
            raise DataFormatError(f"targets {path} hold non-finite values for scene {tok}",
                                  fix="rerun `cddrive cache-metrics --overwrite` for this log")
        out[tok] = values[a:b].astype(np.float32)
    return out


@dataclass(frozen=True)
class _LogTask:
    log_path: str
    maps_root: str | None
    sensor_root: str
    out_path: str
    scene_filter: SceneFilter
    tokens: tuple[str, ...] | None
    targets_file: str
    metric_names: tuple[str, ...]
    anchors: np.ndarray  # (K, 3) vocabulary poses at the future horizon
    config: FeatureConfig
    cameras: bool
    skip_missing: bool


def _load_image(path: Path) -> np.ndarray:
    from PIL import Image
    if not path.is_file():
        raise MissingDataError(f"camera image {path} does not exist",
                               fix="check --data-root and the split's sensor_blobs, pass --cameras off for "
                                   "LiDAR-only features, or --skip-missing to leave such scenes out")
    try:
        with Image.open(path) as img:
            return np.array(img)
    except OSError as exc:
        raise DataFormatError(f"camera image {path} cannot be decoded: {exc}",
                              fix="re-download the image, or pass --skip-missing to leave the scene out") from exc


def _scene_row(window, nmap, task: _LogTask, targets: np.ndarray | None, codec: CellCodec) -> dict[str, Any]:
    """Every cell of one scene's store row (reads its PCD and camera files; the map is already loaded)."""
    from pipelines.scenes.pcd import read_pcd

    from . import builders as b
    cfg = task.config
    offset = cfg.future_frame_offset()
    needed = max(cfg.num_poses, offset)
    if window.num_future_frames < needed:
        raise ConfigError(f"scene {window.token} has {window.num_future_frames} future frames",
                          expected=f">= {needed} (trajectory and the {cfg.future_horizon_s} s future map)",
                          fix="use a scene filter with num_future_frames >= 10 (NAVSIM's)")
    frame = window.current_frame
    root = Path(task.sensor_root)
    if not frame.lidar_path:
        raise MissingDataError(f"scene {window.token} has no lidar_path", fix="check the log file")
    lidar = b.lidar_histogram(read_pcd(root / frame.lidar_path), cfg)
    camera = None
    if task.cameras:
        imgs = []
        for name in b.CAMERA_ORDER:
            cam = frame.cameras.get(name)
            if cam is None or not cam.data_path:
                raise MissingDataError(f"scene {window.token} has no {name} entry", fix="check the log file")
            imgs.append(_load_image(root / cam.data_path))
        camera = b.stitch_cameras(*imgs)
    future = window.future_trajectory(needed)  # (needed, 3)
    # the target is NAVSIM's get_future_trajectory(num_poses): converted as an (num_poses, 3) block of its own
    trajectory = future if needed == cfg.num_poses else window.future_trajectory(cfg.num_poses)
    geometry = b.map_geometry(nmap, frame.ego_pose, cfg)
    base = b.map_classes(geometry, cfg)
    bev = b.bev_semantic_map(base, b.boxes_by_label(frame.annotations), np.zeros(3), cfg)
    fut_frame = window.frames[window.num_history_frames - 1 + offset]
    fut_boxes = b.future_boxes_in_current_frame(fut_frame.annotations, future[offset - 1])
    anchor = b.sample_future_anchor(window.token, len(task.anchors), cfg.future_seed)
    future_bev = b.bev_semantic_map(base, b.boxes_by_label(fut_boxes), task.anchors[anchor], cfg)
    states, valid = b.agent_targets(frame.annotations, cfg)
    if targets is None:
        pdm, pdm_valid = np.zeros((len(task.anchors), len(task.metric_names)), np.float32), False
    else:
        pdm, pdm_valid = targets, True
    if camera is not None and cfg.camera_format == "jpeg":
        camera_cell = _encode_jpeg(camera, cfg.camera_jpeg_quality)
    else:
        camera_cell = None if camera is None else codec.encode(camera)
    return {"token": window.token, "log_name": window.log.name, "status": b.status_vector(frame),
            "trajectory": trajectory.ravel(), "lidar": codec.encode(lidar), "bev": codec.encode(bev),
            "future_bev": codec.encode(future_bev), "future_anchor": anchor, "agent_states": states.ravel(),
            "agent_valid": valid, "pdm": codec.encode(pdm), "pdm_valid": pdm_valid, "camera": camera_cell}


def _encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    import io

    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _build_log(task: _LogTask) -> tuple[str, int, list[Failure], float, int]:
    """Worker: build and write one log's shard. Returns (log, rows, failures, seconds, bytes)."""
    from pipelines.scenes.logs import read_log
    from pipelines.scenes.maps import load_map

    t0 = time.perf_counter()
    log_obj = read_log(task.log_path)
    windows = log_windows(log_obj, task.scene_filter, task.tokens)
    targets = _targets_of_log(Path(task.targets_file), task.metric_names, len(task.anchors))
    nmap = load_map(task.maps_root, log_obj.map_location)
    codec = CellCodec(task.config.compression)
    rows: list[dict[str, Any]] = []
    failures: list[Failure] = []
    for w in windows:
        item = f"{log_obj.name}/{w.token}"
        scene_targets = targets.get(w.token)
        if scene_targets is None:
            reason = (f"scene {w.token} has no PDM targets in {task.targets_file} (cache-metrics records why in "
                      f"its failures.parquet)")
            if not task.skip_missing:
                raise MissingDataError(reason, fix="run `cddrive cache-metrics` on this split, or pass "
                                                   "--skip-missing to keep the scene with pdm_valid = False")
            failures.append(Failure(STAGE, item, MISSING_TARGETS, reason + "; kept with pdm_valid = False"))
        try:
            rows.append(_scene_row(w, nmap, task, scene_targets, codec))
        except CddriveError as exc:
            if not task.skip_missing:
                raise
            failures.append(Failure.from_exception(STAGE, item, exc))
    shard_schema = schema(task.config.num_poses, task.config.num_agents)
    columns = {name: [r[name] for r in rows] for name in shard_schema.names}
    path = write_shard(Path(task.out_path), columns, shard_schema, task.config.compression)
    return log_obj.name, len(rows), failures, time.perf_counter() - t0, path.stat().st_size


@dataclass
class FeatureStoreResult:
    """What a run did: rows in the store, shards built and reused, bytes, failures (by reason)."""

    out_dir: Path
    n_scenes: int = 0
    n_shards_built: int = 0
    n_shards_reused: int = 0
    store_bytes: int = 0
    cameras: bool = False
    failures: list[Failure] = field(default_factory=list)
    failures_path: Path | None = None
    manifest_path: Path | None = None
    elapsed_s: float = 0.0
    built_scenes: int = 0
    build_s: float = 0.0

    @property
    def bytes_per_scene(self) -> float:
        return self.store_bytes / self.n_scenes if self.n_scenes else float("nan")

    def skipped_by_reason(self) -> dict[str, int]:
        return dict(Counter(f.error_type for f in self.failures))


def _resolve_cameras(mode: str, sensor_root: Path, log_names: list[str]) -> bool:
    if mode != "auto":
        return mode == "on"
    have = [(sensor_root / name / "CAM_F0").is_dir() for name in log_names]
    if all(have):
        return True
    if not any(have):
        log.warning("no camera images under %s (no <log>/CAM_F0 folder): building LiDAR-only features "
                    "(the camera input is left out, not zero-filled); pass --cameras on to require them",
                    sensor_root)
        return False
    missing = [n for n, h in zip(log_names, have) if not h][:3]
    raise ConfigError(f"{sum(have)} of {len(have)} logs have camera images under {sensor_root} (none for "
                      f"{missing} ...)", expected="images for every log or for none",
                      fix="pass --cameras on (scenes without images then fail; --skip-missing leaves them out) "
                          "or --cameras off")


def _check_store(out_dir: Path, dims: dict[str, Any], features_hash: str, split_name: str) -> None:
    if not (out_dir / "manifest.json").is_file():
        return
    manifest = read_manifest(out_dir)
    if manifest.stage != STAGE:
        raise ManifestMismatchError(f"{out_dir} holds a {manifest.stage!r} output",
                                    expected="an empty directory or a feature store",
                                    fix="choose another --out")
    diffs = [f"{k}: {manifest.dims.get(k)!r} != {v!r}" for k, v in dims.items() if manifest.dims.get(k) != v]
    if manifest.config_hash != features_hash:
        diffs.append(f"feature config {manifest.config_hash} != {features_hash}")
    if manifest.inputs.get("split") not in (None, split_name):
        diffs.append(f"split {manifest.inputs.get('split')!r} != {split_name!r}")
    if diffs:
        raise ManifestMismatchError(f"feature store {out_dir} was built differently ({'; '.join(diffs)})",
                                    expected="the same feature config, vocabulary, targets and split",
                                    fix="pass --overwrite to rebuild it, or choose another --out")


def cache_features(split: Split, data_root: str | Path, maps_root: str | Path | None, targets_dir: str | Path,
                   vocab: np.ndarray, out_dir: str | Path, config: FeatureStageConfig = FeatureStageConfig(),
                   executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress(), *,
                   vocab_interval_s: float = 0.5, vocab_source: str = "") -> FeatureStoreResult:
    """Build (or complete) the feature store of a split.

    Args:
        split: the resolved split (log folder and scene filter).
        data_root: OpenScene data root (sensor files under sensor_blobs/<data_split>/).
        maps_root: nuPlan maps root (None: $NUPLAN_MAPS_ROOT).
        targets_dir: a `cache-metrics` output made from `vocab`.
        vocab: (K, n, 3) vocabulary poses every `vocab_interval_s` (e.g. `vocab.vocabulary.load_vocabulary`).
        out_dir: the store directory.
    Returns:
        FeatureStoreResult.
    Raises:
        ManifestMismatchError: targets of another vocabulary, or a store built differently (without overwrite);
        EmptySelectionError: no logs; the first bad scene's typed error unless `skip_missing`.
    """
    t_start = time.perf_counter()
    fcfg = config.features
    vocab = check_pose_array(vocab, vocab_source or "vocabulary")
    k = int(vocab.shape[0])
    steps = fcfg.future_horizon_s / vocab_interval_s
    if abs(steps - round(steps)) > 1e-9 or not 1 <= round(steps) <= vocab.shape[1]:
        raise ConfigError(f"the vocabulary has {vocab.shape[1]} poses every {vocab_interval_s} s",
                          expected=f"a pose at the future map's horizon {fcfg.future_horizon_s} s",
                          fix="use a vocabulary of 8 poses x 0.5 s (NAVSIM's)")
    anchors = vocab[:, int(round(steps)) - 1, :]  # (K, 3) poses at the horizon
    targets = read_targets_info(targets_dir, vocabulary_hash(vocab), k)
    out_dir = Path(out_dir)
    from pipelines.scenes.logs import list_logs
    paths = list_logs(split.log_dir, split.scene_filter.log_names)
    if not paths:
        raise EmptySelectionError(f"split {split.name!r} has no logs in {split.log_dir}",
                                  fix="check --data-root / --data-split")
    sensor_root = Path(data_root) / "sensor_blobs" / split.data_split
    cameras = _resolve_cameras(fcfg.cameras, sensor_root, [p.stem for p in paths])
    dims = {"format": FORMAT, "K": k, "n": fcfg.num_poses, "num_agents": fcfg.num_agents,
            "vocab_sha256": targets.vocab_sha256, "benchmark": targets.benchmark,
            "pdm_metric_names": list(targets.metric_names), "cameras": cameras,
            "camera_format": fcfg.camera_format if cameras else None, "future_seed": fcfg.future_seed}
    if not config.overwrite:
        _check_store(out_dir, dims, config_hash(fcfg), split.name)
    inputs = {"split": split.name, "log_dir": str(split.log_dir), "sensor_root": str(sensor_root),
              "targets_dir": str(targets.directory), "targets_manifest": targets.manifest, "vocab": vocab_source}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_manifest(out_dir, STAGE, fcfg, inputs=inputs, dims=dims)

    token_limits = max_scene_tokens(paths, split.scene_filter) if split.scene_filter.max_scenes else {}
    result = FeatureStoreResult(out_dir=out_dir, cameras=cameras)
    todo, done_logs = [], set()
    for p in paths:
        target = shard_path(out_dir, p.stem)
        if not config.overwrite and shard_done(target):
            done_logs.add(p.stem)
            continue
        todo.append(_LogTask(str(p), None if maps_root is None else str(maps_root), str(sensor_root), str(target),
                             split.scene_filter, token_limits.get(str(p)),
                             str(targets.directory / TARGETS_DIR / f"{p.stem}.parquet"), targets.metric_names,
                             anchors, fcfg, cameras, config.skip_missing))
    if config.overwrite:  # shards of logs no longer selected would be read by the Dataset
        wanted = {p.stem for p in paths}
        for stale in (out_dir / SHARDS_DIR).glob(f"*{SHARD_SUFFIX}"):
            if stale.name[: -len(SHARD_SUFFIX)] not in wanted:
                stale.unlink()
    result.n_shards_reused = len(done_logs)
    fpath = out_dir / FAILURES_NAME
    failures = [f for f in read_failures(fpath) if f.item.split("/")[0] in done_logs] if fpath.is_file() else []
    first_error: BaseException | None = None
    t_build = time.perf_counter()
    progress.start(len(todo), "features")
    try:
        for task, outcome in run_tasks(_build_log, todo, executor):
            progress.advance(1)
            if isinstance(outcome, BaseException):
                if config.skip_missing and isinstance(outcome, CddriveError):
                    failures.append(Failure.from_exception(STAGE, Path(task.log_path).stem, outcome))
                    continue
                first_error = first_error or outcome
                continue
            log_name, n_rows, fails, sec, n_bytes = outcome
            log.debug("%s: %d scenes in %.2f s, %d bytes", log_name, n_rows, sec, n_bytes)
            result.n_shards_built += 1
            result.built_scenes += n_rows
            failures.extend(fails)
    finally:
        progress.stop()
        result.build_s = time.perf_counter() - t_build
        result.failures = failures
        result.failures_path = write_failures(fpath, failures)
        shards = sorted((out_dir / SHARDS_DIR).glob(f"*{SHARD_SUFFIX}"))
        result.store_bytes = sum(s.stat().st_size for s in shards)
        result.n_scenes = sum(shard_rows(s) for s in shards)
        result.manifest_path = write_manifest(
            out_dir, STAGE, fcfg, inputs=inputs, dims=dims,
            counts={"scenes": result.n_scenes, "shards": len(shards), "bytes": result.store_bytes,
                    "failures": len(failures), "skipped_by_reason": result.skipped_by_reason()})
        result.elapsed_s = time.perf_counter() - t_start
    if first_error is not None:
        if isinstance(first_error, CddriveError):
            raise first_error
        raise DataFormatError(f"feature caching failed: {type(first_error).__name__}: {first_error}",
                              fix="fix the input, or pass --skip-missing to record bad scenes and go on") \
            from first_error
    return result

