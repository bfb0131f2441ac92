"""Stage functions behind `cddrive cache-metrics` and `cddrive score`.

- `build_metric_cache`: every scene of a split -> its ScoringContext (cache.py), sharded by log, one Arrow
  shard per log written atomically (store.py); a rerun skips finished shards unless `overwrite`; a scene
  that fails (missing map or route, too few frames) is recorded in `failures.parquet` with its reason and the
  run goes on (`fail_fast` stops at the first, after keeping the shards already written); when no scene
  could be cached at all, the first failure is raised. The cache's manifest records a key of what its
  shards depend on (log folder, scene filter, maps root, version, map radius); `default_cache_dir` names
  one directory per key under `pipelines.scenes.paths.cache_root()`, so every command finds the same cache.
- `cache_metrics`: builds (or reuses) the cache, then scores a vocabulary (K, n, 3) in every scene with the
  version's scorer: `targets/<log>.parquet`, one row per (token, vocabulary index) with a column per
  sub-score plus raw progress and the score; `human/<log>.parquet`, the human's sub-scores per scene (so
  targets with and without NAVSIM's human-penalty filter can be derived); the vocabulary upper bound = mean
  over scenes of the best entry's score, and the mean sub-scores.
- `score_file`: trajectories from Parquet rows (token, candidate, poses) or one `.npy` (K, n, 3) applied to
  every scene -> per-candidate sub-scores Parquet and a summary of means.
- `score_in_order`: the scene-by-scene scoring loop (v2 EC pairing of consecutive scenes) that `score_file`
  and `cddrive eval` (pipelines.evaluate) both use: one scoring path.

Trajectories (a vocabulary, or those to score) must cover NAVSIM's 4 s horizon (`check_horizon`; shorter
ones only with `allow_short`); x, y-only poses (K, n, 2) get their headings from the direction of travel,
as vocabularies do (`pipelines.core.geometry.heading_from_xy`).

EP follows NAVSIM's evaluation semantics (each candidate normalised against the PDM-Closed reference only),
as the scorer's `score_trajectories` computes it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import time
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path, write_json_atomic
from pipelines.core.errors import (CddriveError, ConfigError, DataFormatError, EmptySelectionError,
                                   InvalidTrajectoryError, ManifestMismatchError, MissingDataError)
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import (FAILURES_NAME, Failure, error_of, no_success_error, read_failures,
                                     write_failures)
from pipelines.core.geometry import heading_from_xy
from pipelines.core.manifest import read_manifest, write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.scenes.filters import SceneFilter, Split, log_windows, max_scene_tokens
from pipelines.scenes.paths import ENV_MAPS_ROOT, cache_root

from .cache import MetricCacheConfig, build_log_contexts, check_pdm_closed_memory
from .context import BENCHMARK_VERSIONS, SceneType
from .store import (FORMAT, SHARDS_DIR, STAGE, MetricCacheStore, Shard, check_cache_manifest, count_scenes,
                    shard_done, write_cache_manifest, write_shard)
from .unstable import UNSTABLE_BITS, count_unstable

log = logging.getLogger(__name__)

TARGETS_DIR = "targets"
HUMAN_DIR = "human"
HUMAN_AGENT_DIR = "human_agent"
#: per-candidate knife-edge bitmask (pipelines.pdm.unstable.UNSTABLE_BITS)
UNSTABLE_COLUMN = "unstable"
SUMMARY_NAME = "summary.json"
TARGETS_STAGE = "cache-metrics"
SCORE_STAGE = "score"
#: v2 one-stage EC pairing (run_pdm_score_one_stage): a frame follows the previous scene of its log when
#: their start times are at most 0.55 s apart; the first frame of a run has no EC (null, weight 0).
EC_MAX_GAP_US = 550_000
EC_COLUMN = "two_frame_extended_comfort"
#: File metadata of the Parquet outputs (as the extract table's): schema name, version and sampling.
SCORES_SCHEMA = "candidate_scores"
TARGETS_SCHEMA = "metric_targets"
OUTPUT_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class MetricCacheStageConfig:
    """benchmark: "v1" | "v2"; overwrite: redo finished shards; fail_fast: stop at the first failure;
    map_radius_m: drivable-map query half-size; vocab_interval_s: sampling of vocabulary poses (s);
    pdm_closed_memory: "navsim" (PDM-Closed remembers, within a log, what it collided with in the split's earlier
    scenes, as NAVSIM's caching) or "per-scene" (`pipelines.pdm.cache.build_log_contexts`);
    allow_short: score a vocabulary that covers less than NAVSIM's 4 s horizon."""

    benchmark: str = "v2"
    overwrite: bool = False
    fail_fast: bool = False
    map_radius_m: float = 100.0
    vocab_interval_s: float = 0.5
    pdm_closed_memory: str = "navsim"
    allow_short: bool = False

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARK_VERSIONS:
            raise ConfigError(f"unknown benchmark version {self.benchmark!r}", expected="one of v1, v2",
                              fix="pass --benchmark v1 or --benchmark v2")
        if not self.vocab_interval_s > 0:
            raise ConfigError(f"vocab_interval_s = {self.vocab_interval_s}", expected="> 0 seconds")
        check_pdm_closed_memory(self.pdm_closed_memory)


@dataclass
class CacheBuildResult:
    cache_dir: Path
    n_scenes: int = 0
    n_logs: int = 0
    n_skipped_logs: int = 0
    failures: list[Failure] = field(default_factory=list)
    failures_path: Path | None = None
    elapsed_s: float = 0.0
    manifest_path: Path | None = None


# --------------------------------------------------------------------------------------------------
# metric cache
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _CacheTask:
    log_path: str
    maps_root: str | None
    cache_dir: str
    version: str
    map_radius_m: float
    scene_filter: SceneFilter
    tokens: tuple[str, ...] | None
    fail_fast: bool
    pdm_closed_memory: str = "navsim"


def _cache_log(task: _CacheTask) -> tuple[str, int, list[Failure], float]:
    """Worker: cache every scene of one log; write its shard. Returns (log, n ok, failures, seconds)."""
    from pipelines.scenes.logs import read_log
    from pipelines.scenes.maps import load_map

    t0 = time.perf_counter()
    log_obj = read_log(task.log_path)
    windows = log_windows(log_obj, task.scene_filter, task.tokens)
    failures: list[Failure] = []
    item = lambda w: f"{log_obj.name}/{w.token}"  # noqa: E731
    try:
        nmap = load_map(task.maps_root, log_obj.map_location)
    except CddriveError as exc:
        for w in windows:
            failures.append(Failure(STAGE, item(w), type(exc).__name__,
                                    f"scene {w.token}: map {log_obj.map_location!r} unavailable: {exc}"))
        return log_obj.name, 0, failures, time.perf_counter() - t0
    cfg = MetricCacheConfig(version=task.version, map_radius_m=task.map_radius_m,
                            pdm_closed_memory=task.pdm_closed_memory)
    contexts = []
    for w, built in build_log_contexts(windows, nmap, cfg):  # the split's scenes of the log, in window order
        if isinstance(built, Exception):  # recorded with its reason; the shard keeps the other scenes
            reason = str(built) if w.token in str(built) else f"scene {w.token}: {built}"
            failures.append(Failure(STAGE, item(w), type(built).__name__, reason))
            if task.fail_fast:
                return log_obj.name, 0, failures, time.perf_counter() - t0
            continue
        contexts.append(built)
    write_shard(task.cache_dir, log_obj.name, contexts)
    return log_obj.name, len(contexts), failures, time.perf_counter() - t0


def _log_paths(split: Split) -> list[Path]:
    from pipelines.scenes.logs import list_logs
    names = split.scene_filter.log_names
    return list_logs(split.log_dir, names)


def cache_key(split: Split, maps_root: str | Path | None, config: MetricCacheStageConfig) -> str:
    """A hash of everything the shards of a metric cache depend on: the log folder and scene filter of the
    split, the maps root, the benchmark version, the map radius, the PDM-Closed memory setting and the cache
    format (16 hex chars)."""
    maps = maps_root if maps_root is not None else os.environ.get(ENV_MAPS_ROOT)
    blob = {"log_dir": str(Path(split.log_dir).resolve()), "scene_filter": split.scene_filter.to_dict(),
            "maps_root": str(Path(maps).resolve()) if maps else None, "benchmark": config.benchmark,
            "map_radius_m": config.map_radius_m, "pdm_closed_memory": config.pdm_closed_memory,
            "format": FORMAT}
    return hashlib.sha256(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def default_cache_dir(split: Split, maps_root: str | Path | None, config: MetricCacheStageConfig,
                      root: str | Path | None = None) -> Path:
    """The metric cache of (data root, split, benchmark version) that every command uses unless told otherwise:
    `<root>/metric_cache/<version>/<split name>-<cache_key>` (root: `pipelines.scenes.paths.cache_root()`)."""
    base = Path(root) if root is not None else cache_root()
    name = re.sub(r"[^A-Za-z0-9._+-]", "_", split.name)
    return base / "metric_cache" / config.benchmark / f"{name}-{cache_key(split, maps_root, config)}"


def _check_existing(cache_dir: Path, version: str, memory: str, key: str, split: Split, overwrite: bool) -> None:
    """Refuse to add to a directory holding another stage's output, a cache of another version, format or
    PDM-Closed memory setting, or the cache of other inputs (another key): its finished shards would be reused
    as they are. With `overwrite`, a cache of this version that is stale in any of those ways is emptied first,
    so that an interrupted rebuild never leaves its old shards under the new manifest."""
    if not (cache_dir / "manifest.json").is_file():
        return
    manifest = read_manifest(cache_dir)
    if manifest.stage != STAGE or manifest.dims.get("benchmark") != version:
        check_cache_manifest(manifest, cache_dir, version, memory)  # raises: another stage or version
    have_key = manifest.dims.get("content_key")
    stale = ((manifest.dims.get("format"), manifest.dims.get("pdm_closed_memory")) != (FORMAT, memory)
             or have_key not in (None, key))
    if overwrite and stale:
        log.info("emptying metric cache %s (format %s, pdm_closed_memory %s, key %s) to rebuild it", cache_dir,
                 manifest.dims.get("format"), manifest.dims.get("pdm_closed_memory"), have_key)
        shutil.rmtree(cache_dir / SHARDS_DIR, ignore_errors=True)
        (cache_dir / FAILURES_NAME).unlink(missing_ok=True)
        (cache_dir / "manifest.json").unlink()
        return
    check_cache_manifest(manifest, cache_dir, version, memory)
    if have_key not in (None, key):
        raise ManifestMismatchError(
            f"{cache_dir} holds the metric cache of split {manifest.inputs.get('split')!r} "
            f"({manifest.inputs.get('log_dir')}) built from other inputs (log folder, scene filter, maps root or "
            "map radius differ)", expected=f"the cache of split {split.name!r} ({split.log_dir})",
            fix="leave --cache-dir out (every split gets its own cache), choose another directory, or rebuild "
                "this one with `cddrive cache-metrics --overwrite`")


def build_metric_cache(split: Split, maps_root: str | Path | None, cache_dir: str | Path,
                       config: MetricCacheStageConfig = MetricCacheStageConfig(),
                       executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress()
                       ) -> CacheBuildResult:
    """Build (or complete) the metric cache of a split.

    Args:
        split: the resolved split (log folder and scene filter).
        maps_root: nuPlan maps root (None: $NUPLAN_MAPS_ROOT).
        cache_dir: output directory (shards/, manifest.json, failures.parquet).
        config: benchmark version, overwrite, fail_fast.
    Returns:
        CacheBuildResult (scene and log counts, failures).
    Raises:
        MissingDataError: no logs; ManifestMismatchError: the directory holds another version's cache, or the
        cache of other inputs (unless overwrite); the first failure's error when fail_fast, or when no scene
        could be cached at all (e.g. no maps: MissingMapError).
    """
    t_start = time.perf_counter()
    cache_dir = Path(cache_dir)
    version = config.benchmark
    memory = config.pdm_closed_memory
    key = cache_key(split, maps_root, config)
    _check_existing(cache_dir, version, memory, key, split, config.overwrite)
    paths = _log_paths(split)
    if not paths:
        raise EmptySelectionError(f"split {split.name!r} has no logs in {split.log_dir}",
                                  fix="check --data-root / --data-split")
    cache_dir.mkdir(parents=True, exist_ok=True)
    inputs = {"split": split.name, "split_source": split.source, "log_dir": str(split.log_dir),
              "maps_root": None if maps_root is None else str(maps_root)}
    write_cache_manifest(cache_dir, version, config, pdm_closed_memory=memory, key=key, inputs=inputs)
    token_limits = max_scene_tokens(paths, split.scene_filter) if split.scene_filter.max_scenes else {}

    result = CacheBuildResult(cache_dir=cache_dir)
    todo: list[_CacheTask] = []
    done_logs: set[str] = set()
    for p in paths:
        log_name = p.stem
        if not config.overwrite and shard_done(cache_dir, log_name):
            done_logs.add(log_name)
            continue
        todo.append(_CacheTask(str(p), None if maps_root is None else str(maps_root), str(cache_dir), version,
                               config.map_radius_m, split.scene_filter, token_limits.get(str(p)),
                               config.fail_fast, memory))
    result.n_skipped_logs = len(done_logs)
    old_failures: list[Failure] = []
    fpath = cache_dir / FAILURES_NAME
    if fpath.is_file():
        old_failures = [f for f in read_failures(fpath) if f.item.split("/")[0] in done_logs]
    failures: list[Failure] = list(old_failures)
    first_error: BaseException | None = None
    progress.start(len(todo), f"metric cache {version}", unit="logs")
    try:
        with closing(run_tasks(_cache_log, todo, executor)) as results:
            for task, outcome in results:
                progress.advance(1)
                if isinstance(outcome, BaseException):
                    failures.append(Failure.from_exception(STAGE, Path(task.log_path).stem, outcome))
                    first_error = first_error or outcome
                else:
                    _, n_ok, fails, _sec = outcome
                    result.n_scenes += n_ok
                    result.n_logs += 1
                    failures.extend(fails)
                    if fails and first_error is None:
                        first_error = error_of(fails[0], "stopped at the first failure: --fail-fast")
                if config.fail_fast and first_error is not None:
                    break
    finally:
        progress.stop()
        result.failures = failures
        result.failures_path = write_failures(fpath, failures)
        n_total = count_scenes(cache_dir)
        result.manifest_path = write_cache_manifest(cache_dir, version, config, pdm_closed_memory=memory, key=key,
                                                    inputs=inputs, counts={"scenes": n_total,
                                                                           "failures": len(failures)})
        result.elapsed_s = time.perf_counter() - t_start
    if config.fail_fast and first_error is not None:
        if isinstance(first_error, CddriveError):
            raise first_error
        raise DataFormatError(f"metric caching stopped at the first failure: {failures[-1].item}: "
                              f"{failures[-1].reason}", fix="fix the input or run without --fail-fast")
    if n_total == 0 and failures:
        raise no_success_error(failures, "scene", result.failures_path)
    return result


# --------------------------------------------------------------------------------------------------
# scoring helpers
# --------------------------------------------------------------------------------------------------

def subscore_columns(sub: Any) -> dict[str, np.ndarray]:
    """The scorer's SubScores as name -> (K,) arrays (every array field of shape (K,)): float64, except the
    knife-edge bitmask `unstable` (int32)."""
    if dataclasses.is_dataclass(sub):
        items = [(f.name, getattr(sub, f.name)) for f in dataclasses.fields(sub)]
    else:
        items = list(vars(sub).items())
    out = {}
    for name, value in items:
        if value is None or isinstance(value, (str, bytes)):
            continue
        arr = np.asarray(value)
        if arr.ndim == 1 and (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
            out[name] = arr.astype(np.int32 if name == UNSTABLE_COLUMN else np.float64)
    return out


def check_pose_array(poses: np.ndarray, source: str) -> np.ndarray:
    """Validate candidate poses shared by every scene (a vocabulary or a `.npy` to score).

    Args:
        poses: (K, n, 3) local (x, y, heading), or (K, n, 2) x, y only (headings from the direction of travel,
            the rule vocabulary files follow).
    Returns:
        (K, n, 3) float64.
    Raises:
        InvalidTrajectoryError: wrong shape or NaN/inf poses (naming the entries).
    """
    poses = np.asarray(poses)
    if poses.ndim != 3 or poses.shape[-1] not in (2, 3) or poses.shape[0] < 1 or poses.shape[1] < 1:
        raise InvalidTrajectoryError(f"trajectories {source} have shape {poses.shape}",
                                     expected="(K, n, 3) x, y, heading or (K, n, 2) x, y",
                                     fix="pass local poses, K entries of n poses")
    if not np.all(np.isfinite(poses)):
        bad = np.unique(np.nonzero(~np.isfinite(poses))[0])[:5]
        raise InvalidTrajectoryError(f"trajectories {source} have NaN/inf poses (entries {bad.tolist()} ...)",
                                     fix="rebuild or clean the file")
    poses = poses.astype(np.float64)
    if poses.shape[-1] == 2:
        poses = np.concatenate([poses, heading_from_xy(poses)[..., None]], axis=-1)  # (K, n, 3)
    return poses


def load_pose_array(path: str | Path) -> np.ndarray:
    """A plain `.npy` of candidate poses (K, n, 3) or (K, n, 2), finite -> (K, n, 3)."""
    path = Path(path)
    if not path.is_file():
        raise MissingDataError(f"trajectory file {path} does not exist")
    try:
        poses = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise DataFormatError(f"{path} is not a plain .npy array: {exc}", expected="(K, n, 3) float") from exc
    return check_pose_array(poses, str(path))


def check_horizon(num_poses: int, interval_s: float, pdm_cfg, source: str, allow_short: bool = False) -> float:
    """The seconds `num_poses` poses `interval_s` apart cover; refuse less than NAVSIM's horizon (4 s: the
    scorer would hold the last pose for the rest, scoring a different trajectory) unless `allow_short`.

    Raises:
        InvalidTrajectoryError: the horizon is short and `allow_short` is False.
    """
    horizon_s = num_poses * interval_s
    need_s = pdm_cfg.horizon_steps * pdm_cfg.dt_s
    if horizon_s < need_s - 1e-9 and not allow_short:
        raise InvalidTrajectoryError(
            f"trajectories {source} cover {horizon_s:g} s ({num_poses} poses x {interval_s:g} s)",
            expected=f"at least NAVSIM's {need_s:g} s horizon (a shorter trajectory is held at its last pose for "
                     f"the remaining {need_s - horizon_s:g} s)",
            fix="check the interval between poses (--interval / --vocab-interval), or pass --allow-short to "
                "score them as they are")
    return horizon_s


def _finite(token: str, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    for name, arr in cols.items():
        if not np.all(np.isfinite(arr)):
            raise DataFormatError(f"scene {token}: the scorer returned non-finite {name}",
                                  fix="report this scene; its rows are not written")
    return cols


@dataclass(frozen=True, eq=False)
class SceneTargets:
    """One scene's targets: `columns` name -> (K,) (unfiltered sub-scores, progress_m, score_unfiltered, score,
    unstable); `human` name -> (1,) the human as the v2 filter scores it, or None; `human_agent` name -> (1,)
    NAVSIM's HumanAgent row (EP against PDM-Closed, filter and EC as any agent), or None; `human_agent_states`
    (41, 11) its simulated states (the next scene's EC), or None."""

    columns: dict[str, np.ndarray]
    human: dict[str, np.ndarray] | None
    human_agent: dict[str, np.ndarray] | None
    human_agent_states: np.ndarray | None


def score_vocabulary(ctx, vocab: np.ndarray, interval_s: float, pdm_cfg, *,
                     previous_human_agent: tuple[int, np.ndarray] | None = None) -> SceneTargets:
    """Targets of one scene: unfiltered sub-scores of every entry, the NAVSIM score (v2: with the human
    penalty filter on original scenes) and the unfiltered score, the knife-edge bitmask (the unfiltered
    sub-scores' bits and those the filter adds); the human as the filter scores it; and the HumanAgent row,
    scored in the same batch.

    Args:
        previous_human_agent: (t0_us, (41, 11) states) of the HumanAgent in the previous scene of the log when it
            is at most EC_MAX_GAP_US earlier (v2 EC of the HumanAgent row); None: EC null.
    """
    from .scorer import aggregate, apply_human_filter, evaluate
    prev_t0, prev_states = previous_human_agent if previous_human_agent is not None else (None, None)
    ev = evaluate(ctx, vocab, interval_s, pdm_cfg, human_filter=False, human_agent=True,
                  previous_human_agent_states=prev_states, previous_t0_us=prev_t0)
    raw = ev.candidates
    filtering = pdm_cfg.human_penalty_filter and ev.human is not None and ctx.scene_type == SceneType.ORIGINAL

    def filtered(sub):
        return aggregate(apply_human_filter(sub, ev.human), pdm_cfg) if filtering else sub

    cols = subscore_columns(raw)
    cols["score_unfiltered"] = cols.pop("score")
    agent = filtered(raw)
    cols["score"] = np.asarray(agent.score, dtype=np.float64)
    cols[UNSTABLE_COLUMN] = (raw.unstable | agent.unstable).astype(np.int32)
    human = None if ev.human is None else _finite(ctx.token, subscore_columns(ev.human))
    human_agent = None
    if ev.human_agent is not None:
        human_agent = subscore_columns(filtered(ev.human_agent))
        if EC_COLUMN not in human_agent and pdm_cfg.version == "v2":
            human_agent[EC_COLUMN] = np.full(1, np.nan)  # first scene of a run: EC undefined (null), weight 0
    return SceneTargets(_finite(ctx.token, cols), human, human_agent, ev.human_agent_states)


@dataclass(frozen=True)
class _TargetTask:
    shard: str
    out_dir: str
    version: str
    vocab: np.ndarray
    interval_s: float
    vocab_sha256: str = ""


def _targets_shard(task: _TargetTask) -> tuple[str, int, list[Failure]]:
    from .config import get_config
    pdm_cfg = get_config(task.version)
    vocab = task.vocab
    shard = Shard(Path(task.shard))
    log_name = Path(task.shard).name[: -len(".scenes.arrow")]
    rows: dict[str, list] = {}
    hrows: dict[str, list] = {}
    arows: dict[str, list] = {}
    failures = []
    k = vocab.shape[0]
    previous: tuple[int, np.ndarray] | None = None  # the HumanAgent's (t0, states) in the last scored scene
    for i in range(len(shard)):
        token = shard.tokens[i]
        try:
            ctx = shard.context(i)
            prev = previous if previous is not None and 0 < ctx.t0_us - previous[0] <= EC_MAX_GAP_US else None
            targets = score_vocabulary(ctx, vocab, task.interval_s, pdm_cfg, previous_human_agent=prev)
        except Exception as exc:
            failures.append(Failure(TARGETS_STAGE, f"{log_name}/{token}", type(exc).__name__,
                                    str(exc) if token in str(exc) else f"scene {token}: {exc}"))
            continue
        previous = None if targets.human_agent_states is None else (ctx.t0_us, targets.human_agent_states)
        rows.setdefault("token", []).extend([token] * k)
        rows.setdefault("vocab_index", []).extend(range(k))
        for name, arr in targets.columns.items():
            rows.setdefault(name, []).extend(arr.tolist())
        for table, cols in ((hrows, targets.human), (arows, targets.human_agent)):
            if cols is not None:
                table.setdefault("token", []).append(token)
                for name, arr in cols.items():
                    table.setdefault(name, []).append(_nullable(arr[0]))
    out = Path(task.out_dir)
    meta = {"benchmark": task.version, "interval_s": task.interval_s, "K": k, "num_poses": vocab.shape[1],
            "vocab_sha256": task.vocab_sha256}
    _write_parquet(out / TARGETS_DIR / f"{log_name}.parquet", rows, {"token": pa.string(), "vocab_index": pa.int32()},
                   schema=TARGETS_SCHEMA, metadata=meta)
    _write_parquet(out / HUMAN_DIR / f"{log_name}.parquet", hrows, {"token": pa.string()},
                   schema="human_scores", metadata={"benchmark": task.version})
    _write_parquet(out / HUMAN_AGENT_DIR / f"{log_name}.parquet", arows, {"token": pa.string()},
                   schema="human_agent_scores", metadata={"benchmark": task.version})
    return log_name, len(set(rows.get("token", []))), failures


def _nullable(value: Any) -> Any:
    """A Python scalar for a Parquet cell; NaN -> None (null)."""
    v = value.item() if hasattr(value, "item") else value
    return None if isinstance(v, float) and np.isnan(v) else v


def _write_parquet(path: Path, cols: dict[str, list], types: dict[str, pa.DataType], *, schema: str,
                   metadata: dict[str, Any]) -> Path:
    """Write columns (float64 unless `types` says otherwise; `unstable` int32) with file metadata
    `cddrive.schema` = `schema`, `cddrive.schema_version`, `cddrive.<key>` for every `metadata` item and, with
    an `unstable` column, its bit names (`cddrive.unstable_bits`)."""
    types = {UNSTABLE_COLUMN: pa.int32(), **types}
    arrays = {n: pa.array(v, type=types.get(n, pa.float64())) for n, v in cols.items()}
    table = pa.table(arrays) if arrays else pa.table({n: pa.array([], type=t) for n, t in types.items()
                                                     if n != UNSTABLE_COLUMN})
    meta = {"cddrive.schema": schema, "cddrive.schema_version": str(OUTPUT_SCHEMA_VERSION)}
    meta.update({f"cddrive.{k}": str(v) for k, v in metadata.items()})
    if UNSTABLE_COLUMN in table.column_names:
        meta["cddrive.unstable_bits"] = json.dumps(UNSTABLE_BITS)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **{k.encode(): v.encode()
                                                                               for k, v in meta.items()}})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path


@dataclass
class TargetsResult:
    out_dir: Path
    cache: CacheBuildResult
    n_scenes: int
    vocab_size: int
    upper_bound: float | None
    mean_subscores: dict[str, float]
    oracle_subscores: dict[str, float]
    failures: list[Failure]
    failures_path: Path | None
    elapsed_s: float
    manifest_path: Path | None = None


def vocabulary_hash(vocab: np.ndarray) -> str:
    """The 16-hex-digit hash stages record for a vocabulary ((K, n, 3) poses as float64), e.g. `vocab_sha256`."""
    return hashlib.sha256(np.ascontiguousarray(np.asarray(vocab, dtype=np.float64)).tobytes()).hexdigest()[:16]


def cache_metrics(split: Split, maps_root: str | Path | None, cache_dir: str | Path, vocab: np.ndarray,
                  out_dir: str | Path, config: MetricCacheStageConfig = MetricCacheStageConfig(),
                  executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress(), *,
                  vocab_source: str = "") -> TargetsResult:
    """Build or reuse the metric cache, then score a vocabulary in every cached scene.

    Args:
        vocab: (K, n, 3) local poses sampled every `config.vocab_interval_s` (e.g. the `poses` of
            `vocab.vocabulary.load_vocabulary`, which the CLI uses to read vocabulary files).
        vocab_source: where the vocabulary came from (recorded in the manifest).
        out_dir: output directory (targets/, human/, summary.json, manifest.json, failures.parquet).
    Returns:
        TargetsResult with the vocabulary upper bound and mean sub-scores.
    Raises:
        InvalidTrajectoryError: a vocabulary shorter than NAVSIM's 4 s horizon (unless allow_short).
        The first failure's error when no scene could be scored (see also `build_metric_cache`).
    """
    from .config import get_config
    t0 = time.perf_counter()
    vocab_dtype = str(np.asarray(vocab).dtype)
    vocab = check_pose_array(vocab, vocab_source or "vocabulary")  # float64: exact for float32 / float16 files
    check_horizon(vocab.shape[1], config.vocab_interval_s, get_config(config.benchmark), vocab_source or "vocabulary",
                  config.allow_short)
    out_dir = Path(out_dir)
    vocab_hash = vocabulary_hash(vocab)
    targets_dims = {"benchmark": config.benchmark, "K": int(vocab.shape[0]), "n": int(vocab.shape[1]),
                    "interval_s": config.vocab_interval_s, "vocab_sha256": vocab_hash}
    if (out_dir / "manifest.json").is_file() and not config.overwrite:  # finished shards are reused only
        read_manifest(out_dir, stage=TARGETS_STAGE).require(  # for the same vocabulary and version
            source=out_dir, fix="these targets were made from another vocabulary or version: pass --overwrite "
                                "to replace them, or choose another --out", **targets_dims)
    cache = build_metric_cache(split, maps_root, cache_dir, config, executor, progress)
    store = MetricCacheStore(cache_dir, config.benchmark, config.pdm_closed_memory)
    out_dir.mkdir(parents=True, exist_ok=True)
    shards = store.shard_paths()
    tasks = []
    for sp in shards:
        log_name = sp.name[: -len(".scenes.arrow")]
        target = out_dir / TARGETS_DIR / f"{log_name}.parquet"
        if not config.overwrite and target.is_file() and target.stat().st_mtime >= sp.stat().st_mtime:
            continue
        tasks.append(_TargetTask(str(sp), str(out_dir), config.benchmark, vocab, config.vocab_interval_s,
                                 vocab_hash))
    failures: list[Failure] = []
    progress.start(len(tasks), f"scoring {vocab.shape[0]} entries", unit="logs")
    try:
        with closing(run_tasks(_targets_shard, tasks, executor)) as results:
            for task, outcome in results:
                progress.advance(1)
                if isinstance(outcome, BaseException):
                    failures.append(Failure.from_exception(TARGETS_STAGE, Path(task.shard).name, outcome))
                else:
                    failures.extend(outcome[2])
                if config.fail_fast and failures:
                    break
    finally:
        progress.stop()
    fpath = write_failures(out_dir / FAILURES_NAME, cache.failures + failures)
    summary = summarize_targets(out_dir)
    write_json_atomic(out_dir / SUMMARY_NAME, summary)
    manifest = write_manifest(out_dir, TARGETS_STAGE, config,
                              inputs={"cache_dir": str(cache_dir), "vocab": vocab_source, "vocab_dtype": vocab_dtype,
                                      "split": split.name, "split_source": split.source},
                              dims=targets_dims,
                              counts={"scenes": summary["n_scenes"], "failures": len(cache.failures + failures)})
    if config.fail_fast and failures:
        raise DataFormatError(f"scoring stopped at the first failure: {failures[0].item}: {failures[0].reason}",
                              fix="fix the input or run without --fail-fast")
    if summary["n_scenes"] == 0 and cache.failures + failures:
        raise no_success_error(cache.failures + failures, "scene", fpath)
    return TargetsResult(out_dir, cache, summary["n_scenes"], int(vocab.shape[0]), summary["upper_bound"],
                         summary["mean_subscores"], summary["oracle_subscores"], cache.failures + failures, fpath,
                         time.perf_counter() - t0, manifest)


def read_targets(out_dir: str | Path) -> pa.Table:
    """All target rows (token, vocab_index, sub-scores, score) of a `cache-metrics` output."""
    files = sorted((Path(out_dir) / TARGETS_DIR).glob("*.parquet"))
    if not files:
        raise MissingDataError(f"no targets under {out_dir}", fix="run `cddrive cache-metrics` first")
    return pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")


def _read_dir(directory: Path) -> pa.Table | None:
    tables = [pq.read_table(f) for f in sorted(directory.glob("*.parquet"))]
    tables = [t for t in tables if t.num_rows]
    return pa.concat_tables(tables, promote_options="default") if tables else None


def _column_means(table: pa.Table, skip: tuple[str, ...]) -> dict[str, float]:
    """Mean of every numeric column over its non-null rows (NaN when all are null)."""
    out = {}
    for c in table.column_names:
        if c in skip:
            continue
        v = table.column(c).to_numpy(zero_copy_only=False).astype(np.float64)
        out[c] = float(np.nanmean(v)) if np.any(~np.isnan(v)) else float("nan")
    return out


def summarize_targets(out_dir: str | Path) -> dict[str, Any]:
    """Upper bound (mean over scenes of the best entry's score), mean / oracle sub-scores, the knife-edge counts
    (`unstable`: rows with any bit, rows per sub-score) and the HumanAgent's means (`human_agent`: NAVSIM's
    HumanAgent benchmark figures on these scenes, n_scenes and the scenes its EC covers)."""
    table = _read_dir(Path(out_dir) / TARGETS_DIR)
    if table is None:
        return {"n_scenes": 0, "upper_bound": None, "mean_subscores": {}, "oracle_subscores": {}}
    tokens = np.asarray(table.column("token").to_pylist(), dtype=object)
    _, inv = np.unique(tokens, return_inverse=True)
    score = table.column("score").to_numpy()
    n = int(inv.max()) + 1
    best = np.full(n, -np.inf)
    np.maximum.at(best, inv, score)
    # first entry reaching the best score, per scene
    is_best = score == best[inv]
    first_best = np.full(n, -1)
    rows = np.nonzero(is_best)[0]
    for r in rows[::-1]:
        first_best[inv[r]] = r
    names = [c for c in table.column_names if c not in ("token", "vocab_index", UNSTABLE_COLUMN)]
    mean = {c: float(np.mean(table.column(c).to_numpy())) for c in names}
    oracle = {c: float(np.mean(table.column(c).to_numpy()[first_best])) for c in names}
    out = {"n_scenes": n, "upper_bound": float(best.mean()), "mean_subscores": mean, "oracle_subscores": oracle}
    if UNSTABLE_COLUMN in table.column_names:
        masks = table.column(UNSTABLE_COLUMN).to_numpy()
        out["unstable"] = {**count_unstable(masks), "scenes": int(len(np.unique(inv[masks != 0])))}
    agents = _read_dir(Path(out_dir) / HUMAN_AGENT_DIR)
    if agents is not None:
        summary = {"n_scenes": agents.num_rows, **_column_means(agents, ("token", UNSTABLE_COLUMN))}
        if EC_COLUMN in agents.column_names:
            summary["n_scenes_with_ec"] = agents.num_rows - agents.column(EC_COLUMN).null_count
        if UNSTABLE_COLUMN in agents.column_names:
            summary["unstable"] = count_unstable(agents.column(UNSTABLE_COLUMN).to_numpy())
        out["human_agent"] = summary
    return out


# --------------------------------------------------------------------------------------------------
# cddrive score
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ScoreConfig:
    """benchmark: version; interval_s: sampling of the input poses (s); fail_fast: stop at a bad scene;
    pdm_closed_memory: of the metric cache scored against ("navsim" or "per-scene", see MetricCacheStageConfig);
    allow_short: score trajectories that cover less than NAVSIM's 4 s horizon."""

    benchmark: str = "v2"
    interval_s: float = 0.5
    fail_fast: bool = False
    pdm_closed_memory: str = "navsim"
    allow_short: bool = False

    def __post_init__(self) -> None:
        if self.benchmark not in BENCHMARK_VERSIONS:
            raise ConfigError(f"unknown benchmark version {self.benchmark!r}", expected="one of v1, v2",
                              fix="pass --benchmark v1 or --benchmark v2")
        check_pdm_closed_memory(self.pdm_closed_memory)
        if not self.interval_s > 0:
            raise ConfigError(f"interval_s = {self.interval_s}", expected="> 0 seconds")


@dataclass
class ScoreResult:
    """out_path: the scores Parquet; means: sub-score -> mean over the rows that have it; scenes_per_mean:
    sub-score -> scenes that have it (v2 EC only where the scene 0.5 s earlier was scored too)."""

    out_path: Path
    n_scenes: int
    n_rows: int
    means: dict[str, float]
    failures: list[Failure]
    failures_path: Path | None
    elapsed_s: float
    scenes_per_mean: dict[str, int] = field(default_factory=dict)
    cache_dir: Path | None = None


def _candidate_column(names: list) -> tuple[list, pa.DataType]:
    """Candidate names as a column: int64 when every name is an integer (a `.npy` index), else strings."""
    if all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in names):
        return [int(n) for n in names], pa.int64()
    return [str(n) for n in names], pa.string()


def read_trajectories(path: str | Path) -> tuple[dict[str, tuple[list, np.ndarray]] | None, np.ndarray | None]:
    """Trajectories to score: Parquet rows (token, candidate, poses) -> per token (names, (K, n, 3)), or one
    `.npy` (K, n, 3) / (K, n, 2) applied to every scene -> (None, (K, n, 3)).

    Parquet `poses` are flat n * 3 values or a list of [x, y, heading] or [x, y] (headings from the direction
    of travel); `candidate` (optional, default the row number) keeps its type.
    """
    path = Path(path)
    if not path.exists():
        raise MissingDataError(f"trajectory file {path} does not exist")
    if path.suffix == ".npy":
        return None, load_pose_array(path)
    table = pq.read_table(path)
    for col in ("token", "poses"):
        if col not in table.column_names:
            raise DataFormatError(f"{path} has columns {table.column_names}",
                                  expected="token, candidate, poses (flat n*3 or list of [x, y, heading])")
    tokens = table.column("token").to_pylist()
    cands = table.column("candidate").to_pylist() if "candidate" in table.column_names else list(range(len(tokens)))
    poses = table.column("poses").to_pylist()
    per: dict[str, tuple[list, list[np.ndarray]]] = {}
    for t, c, p in zip(tokens, cands, poses):
        arr = np.asarray(p, dtype=np.float64)
        if arr.ndim == 1:
            if arr.size % 3:
                raise InvalidTrajectoryError(f"candidate {c!r} of scene {t} has {arr.size} values",
                                             expected="a multiple of 3 (x, y, heading)")
            arr = arr.reshape(-1, 3)
        per.setdefault(str(t), ([], []))
        per[str(t)][0].append(c)
        per[str(t)][1].append(arr)
    out = {}
    for t, (names, arrs) in per.items():
        lens = {a.shape for a in arrs}
        if len(lens) != 1:
            raise InvalidTrajectoryError(f"scene {t} has candidates of shapes {sorted(lens)}",
                                         expected="the same number of poses for every candidate of a scene")
        out[t] = (names, check_pose_array(np.stack(arrs), f"{path} scene {t}"))
    return out, None


@dataclass(frozen=True)
class SceneTrajectories:
    """Trajectories to score in one scene: token, candidate names (EC pairs a candidate with the candidate
    of the same name in the previous frame), poses (K, n, 3) local to t0, and their spacing (s)."""

    token: str
    names: Sequence[Any]
    poses: np.ndarray
    interval_s: float


def score_in_order(store: MetricCacheStore, items: Iterable[SceneTrajectories], pdm_cfg: Any
                   ) -> Iterator[tuple[SceneTrajectories, dict[str, np.ndarray] | CddriveError]]:
    """Score scenes one after another as NAVSIM's evaluation does; the one scoring path of `score` and `eval`.

    v2 one-stage EC (run_pdm_score_one_stage): each candidate's simulated states are kept, and a scene that
    follows the previously scored scene of its log by at most 0.55 s gets the two-frame extended comfort of
    every candidate against the same-named candidate there; otherwise EC is NaN (left out, weight 0).
    Items must come in time order within a log (the cache's order).

    Yields:
        (item, name -> (K,) float sub-scores incl. score) or (item, the CddriveError of a bad scene).
    """
    from .scorer import score_trajectories
    with_ec = pdm_cfg.version == "v2"
    previous: dict[str, tuple[int, dict[str, int], np.ndarray]] = {}  # log -> (t0, name index, states)
    for item in items:
        names = list(item.names)
        try:
            ctx = store.load(item.token)
            prev_states, prev_t0 = None, None
            if with_ec:
                prev = previous.get(ctx.log_name)
                if prev is not None and 0 < ctx.t0_us - prev[0] <= EC_MAX_GAP_US and all(n in prev[1] for n in names):
                    prev_states, prev_t0 = prev[2][[prev[1][n] for n in names]], prev[0]
            scored, states = score_trajectories(ctx, item.poses, item.interval_s, pdm_cfg, previous_states=prev_states,
                                                previous_t0_us=prev_t0, return_states=True)
            if with_ec:
                previous[ctx.log_name] = (ctx.t0_us, {n: i for i, n in enumerate(names)}, states)
            sub = subscore_columns(scored)
            for name, arr in sub.items():
                if not np.all(np.isfinite(arr)):
                    raise DataFormatError(f"scene {item.token}: non-finite {name} from the scorer")
            if with_ec and EC_COLUMN not in sub:  # first frame of a run: EC undefined (null), weight 0
                sub[EC_COLUMN] = np.full(len(names), np.nan)
        except CddriveError as exc:
            yield item, exc
            continue
        yield item, sub


def score_file(split: Split, maps_root: str | Path | None, cache_dir: str | Path | None, traj_path: str | Path,
               out_path: str | Path, config: ScoreConfig = ScoreConfig(),
               executor: ExecutorConfig = ExecutorConfig(), progress: Progress = NullProgress()) -> ScoreResult:
    """Score trajectories on a split's scenes (building the metric cache where missing).

    Args:
        cache_dir: the metric cache to use or build; None: `default_cache_dir` (the one cache-metrics uses).
    Returns:
        ScoreResult; the Parquet at `out_path` has token, candidate and one column per sub-score + score, and
        file metadata (`cddrive.schema` = candidate_scores, version, benchmark, interval_s, split).
    Raises:
        InvalidTrajectoryError: trajectories shorter than NAVSIM's 4 s horizon (unless allow_short).
        The first failure's error when no scene could be cached (e.g. MissingMapError); EmptySelectionError
        when none of the trajectories' scenes is in the split.
    """
    t0 = time.perf_counter()
    from .config import get_config
    per_token, shared = read_trajectories(traj_path)
    pdm_cfg = get_config(config.benchmark)
    arrays = [shared] if shared is not None else [a for _, a in per_token.values()]
    for n in sorted({a.shape[1] for a in arrays}):
        check_horizon(n, config.interval_s, pdm_cfg, str(traj_path), config.allow_short)
    stage_cfg = MetricCacheStageConfig(benchmark=config.benchmark, fail_fast=config.fail_fast,
                                       pdm_closed_memory=config.pdm_closed_memory)
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(split, maps_root, stage_cfg)
    out_path = Path(out_path)
    fpath_out = out_path.with_name(out_path.stem + ".failures.parquet")
    try:
        cache = build_metric_cache(split, maps_root, cache_dir, stage_cfg, executor, progress)
    except CddriveError:  # e.g. no scene could be cached: its failures go next to the scores too
        cached_failures = cache_dir / FAILURES_NAME
        write_failures(fpath_out, read_failures(cached_failures) if cached_failures.is_file() else [])
        raise
    store = MetricCacheStore(cache_dir, config.benchmark, config.pdm_closed_memory)
    tokens = store.tokens() if per_token is None else [t for t in per_token if t in store]
    failures = list(cache.failures)
    if per_token is not None:
        for t in per_token:
            if t not in store:
                failures.append(Failure(SCORE_STAGE, t, "MissingDataError",
                                        f"scene {t} is not a cached scene of split {split.name}"))
    if not tokens:
        write_failures(fpath_out, failures)
        failed = {f.item.split("/")[-1] for f in cache.failures}
        if cache.failures and (per_token is None or failed & set(per_token)):
            raise no_success_error(cache.failures, "scene", fpath_out)
        raise EmptySelectionError(f"no scene of {traj_path} is in split {split.name}",
                                  fix="score on the split the trajectories were made for")
    order = {t: i for i, t in enumerate(store.tokens())}
    tokens = sorted(tokens, key=order.__getitem__)  # cache order: by log, then time
    shared_names = list(range(len(shared))) if shared is not None else None
    items = (SceneTrajectories(t, *(per_token[t] if per_token is not None else (shared_names, shared)),
                               config.interval_s) for t in tokens)
    cols: dict[str, list] = {"token": [], "candidate": []}
    progress.start(len(tokens), "scoring", unit="scenes")
    try:
        for item, outcome in score_in_order(store, items, pdm_cfg):
            progress.advance(1)
            if isinstance(outcome, CddriveError):
                failures.append(Failure.from_exception(SCORE_STAGE, item.token, outcome))
                if config.fail_fast:
                    raise outcome
                continue
            cols["token"].extend([item.token] * len(item.names))
            cols["candidate"].extend(item.names)
            for name, arr in outcome.items():
                cols.setdefault(name, []).extend(None if np.isnan(v) else v for v in arr.tolist())
    finally:
        progress.stop()
    cols["candidate"], cand_type = _candidate_column(cols["candidate"])
    _write_parquet(out_path, cols, {"token": pa.string(), "candidate": cand_type}, schema=SCORES_SCHEMA,
                   metadata={"benchmark": config.benchmark, "interval_s": config.interval_s, "split": split.name})
    fpath = write_failures(fpath_out, failures)
    means, scenes_per_mean = _score_means(cols)
    n_scenes = len(set(cols["token"]))
    write_json_atomic(out_path.with_name(out_path.stem + ".summary.json"),
                      {"n_scenes": n_scenes, "n_rows": len(cols["token"]), "means": means,
                       "scenes_per_mean": scenes_per_mean, "benchmark": config.benchmark,
                       "pdm_closed_memory": config.pdm_closed_memory, "interval_s": config.interval_s,
                       "split": split.name, "split_source": split.source, "cache_dir": str(cache_dir),
                       "failures": len(failures),
                       "unstable": count_unstable(np.asarray(cols.get(UNSTABLE_COLUMN, []), dtype=np.int64))})
    return ScoreResult(out_path, n_scenes, len(cols["token"]), means, failures, fpath,
                       time.perf_counter() - t0, scenes_per_mean, cache_dir)


def _score_means(cols: dict[str, list]) -> tuple[dict[str, float], dict[str, int]]:
    """Per sub-score column: the mean over its non-null rows, and the number of scenes with a value."""
    tokens = cols["token"]
    means, scenes = {}, {}
    for name, values in cols.items():
        if name in ("token", "candidate", UNSTABLE_COLUMN):
            continue
        have = [(t, v) for t, v in zip(tokens, values) if v is not None]
        if have:
            means[name] = float(np.mean([v for _, v in have]))
        scenes[name] = len({t for t, _ in have})
    return means, scenes
