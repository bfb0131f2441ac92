"""Stage `cddrive extract`: the scenes of a split -> the expert-trajectory table (Parquet).

For every scene the split's filter selects (NAVSIM's windowing, `pipelines.scenes.filters`), computes
what NAVSIM's `Scene.get_future_trajectory(num_poses)` and `Scene.get_history_trajectory()` return
(navsim-data.md section 3; NAVSIM `navsim/common/dataclasses.py`, main @ v2.2): the logged global
rear-axle poses of the frames after (and up to) the current frame, expressed in the current frame with
`pipelines.core.geometry.absolute_to_relative_se2` (NAVSIM's float operations, so the table holds NAVSIM's
numbers to the bit). The work is vectorised per log: all windows of a log are gathered as one (W, n, 3)
array of global poses and transformed at once (one (n, 3) block per window, as upstream converts it).

Logs are independent tasks (`pipelines.core.executors.run_tasks`). A bad log (truncated pickle, malformed
frame) or a bad scene (NaN poses) stops the run with an error naming it, or, with `skip_bad`, is recorded
in a failures file with its reason and left out. Outputs are written atomically:

    --out file.parquet   file.parquet, file.failures.parquet, file.manifest.json (next to it)
    --out dir/           dir/part-#####.parquet, dir/failures.parquet, dir/manifest.json; the directory
                         is assembled under a temporary name and renamed into place
"""
from __future__ import annotations

import contextlib
import logging
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from pipelines.core.errors import CddriveError, ConfigError, EmptySelectionError, InvalidTrajectoryError
from pipelines.core.executors import ExecutorConfig, run_tasks
from pipelines.core.failures import FAILURES_NAME, Failure, write_failures
from pipelines.core.geometry import absolute_to_relative_se2
from pipelines.core.manifest import MANIFEST_NAME, read_manifest, write_manifest
from pipelines.core.progress import NullProgress, Progress
from pipelines.scenes.filters import SceneFilter, Split, limit_scenes, scene_windows
from pipelines.scenes.logs import list_logs, read_log
from pipelines.scenes.model import FRAME_INTERVAL_S, Log

from .trajectories import COMMAND_NAMES, ExpertTrajectories, command_index, nonfinite_rows, write_trajectories

logger = logging.getLogger(__name__)

STAGE = "extract"


@dataclass(frozen=True)
class ExtractConfig:
    """Settings of `cddrive extract`.

    num_poses: future poses per scene (NAVSIM agents use 8, i.e. 4 s); at most the filter's num_future_frames.
    interval_s: seconds between poses, i.e. between log frames (0.5 s in OpenScene); recorded in the table.
    skip_bad: record bad logs/scenes in the failures file and go on, instead of stopping at the first.
    shard_rows: rows per shard file when the output is a directory.
    """

    num_poses: int = 8
    interval_s: float = FRAME_INTERVAL_S
    skip_bad: bool = False
    shard_rows: int = 50_000

    def __post_init__(self) -> None:
        if self.num_poses < 1:
            raise ConfigError(f"num_poses = {self.num_poses}", expected=">= 1 future poses")
        if not self.interval_s > 0:
            raise ConfigError(f"interval_s = {self.interval_s}", expected="> 0 seconds")
        if self.shard_rows < 1:
            raise ConfigError(f"shard_rows = {self.shard_rows}", expected=">= 1")


@dataclass(frozen=True)
class ExtractResult:
    """What `run_extract` wrote and counted."""

    out: Path
    files: tuple[Path, ...]
    failures_path: Path
    manifest_path: Path
    n_scenes: int
    n_logs: int
    failures: tuple[Failure, ...]
    command_counts: dict[str, int] = field(default_factory=dict)
    elapsed_s: float = 0.0


# --------------------------------------------------------------------------------------------- maths
def window_trajectories(ego_pose: np.ndarray, current: np.ndarray, num_history: int,
                        num_poses: int) -> tuple[np.ndarray, np.ndarray]:
    """Future and history trajectories of many scenes of one log, in each scene's current frame.

    Args:
        ego_pose: (F, 3) global rear-axle (x, y, heading) of the log's frames.
        current: (W,) int index of each scene's current frame; current - num_history + 1 >= 0 and
            current + num_poses < F.
        num_history: H, history poses including the current one.
        num_poses: n, future poses (the current pose is not included).
    Returns (each window's rows bit for bit what NAVSIM's Scene methods return for it):
        future: (W, n, 3) local poses at 1..n frames after the current one (NAVSIM get_future_trajectory).
        history: (W, H, 3) local poses of the H frames up to the current one; the last is (0, 0, 0)
            (NAVSIM get_history_trajectory).
    """
    ego_pose = np.asarray(ego_pose, dtype=np.float64)
    current = np.asarray(current, dtype=np.int64)
    origin = ego_pose[current]                                        # (W, 3)
    fut_idx = current[:, None] + np.arange(1, num_poses + 1)          # (W, n)
    hist_idx = current[:, None] + np.arange(1 - num_history, 1)       # (W, H)
    future = absolute_to_relative_se2(ego_pose[fut_idx], origin)      # (W, n, 3)
    history = absolute_to_relative_se2(ego_pose[hist_idx], origin)    # (W, H, 3)
    return future, history


# --------------------------------------------------------------------------------------------- per log
@dataclass(frozen=True)
class _Task:
    log_paths: tuple[str, ...]
    scene_filter: SceneFilter          # tokens stripped (sent once per task in `tokens`)
    tokens: frozenset[str] | None
    num_poses: int
    interval_s: float
    skip_bad: bool


@dataclass(frozen=True)
class _LogOutcome:
    log_path: str
    table: ExpertTrajectories | None
    failures: tuple[Failure, ...]


def extract_log(log: Log, scene_filter: SceneFilter, num_poses: int, interval_s: float = FRAME_INTERVAL_S, *,
                tokens: frozenset[str] | None = None, skip_bad: bool = False
                ) -> tuple[ExpertTrajectories, list[Failure]]:
    """The expert-trajectory rows of one log's scenes.

    Args:
        log: the log.
        scene_filter: NAVSIM windowing (num_history_frames, num_future_frames, frame_interval, has_route,
            tokens); `max_scenes` is applied across logs by the caller.
        num_poses: future poses per scene (<= scene_filter.num_future_frames).
        interval_s: the pose interval recorded in the table.
        tokens: if given, keep only scenes whose token is in it (overrides scene_filter.tokens).
        skip_bad: drop scenes with non-finite values and return them as failures instead of raising.
    Returns:
        (rows, failures). rows may be empty.
    Raises:
        InvalidTrajectoryError: a scene with NaN/inf poses, velocity or acceleration (naming its token),
            unless skip_bad.
    """
    if tokens is None and scene_filter.tokens is not None:
        tokens = frozenset(scene_filter.tokens)
    windows = scene_windows(log, scene_filter.replace(tokens=None) if scene_filter.tokens is not None
                            else scene_filter)
    h = scene_filter.num_history_frames
    current = np.fromiter((w.current_index for w in windows), dtype=np.int64, count=len(windows))  # (W,)
    if tokens is not None and len(current):
        log_tokens = log.tokens
        keep = np.fromiter((log_tokens[c] in tokens for c in current), dtype=bool, count=len(current))
        current = current[keep]
    if len(current):
        ego_pose = log.ego_pose
        if ego_pose.ndim != 2 or ego_pose.shape[1] != 3:
            raise InvalidTrajectoryError(f"log {log.name} has ego poses of shape {ego_pose.shape}",
                                         expected="(frames, 3)")
        future, history = window_trajectories(ego_pose, current, h, num_poses)   # (W, n, 3), (W, H, 3)
        dyn = log.ego_dynamic_state[current]                                     # (W, 4)
    else:
        future, history, dyn = np.zeros((0, num_poses, 3)), np.zeros((0, h, 3)), np.zeros((0, 4))
    _check_frame_spacing(log, interval_s)
    failures: list[Failure] = []
    if not (np.isfinite(future).all() and np.isfinite(history).all() and np.isfinite(dyn).all()):
        bad, reasons = nonfinite_rows(future, history, dyn[:, :2], dyn[:, 2:4])
        bad_rows = np.flatnonzero(bad)
        if not skip_bad:
            row = int(bad_rows[0])
            raise InvalidTrajectoryError(
                f"scene {log.tokens[current[row]]} (log {log.name}, frame {int(current[row])}) has non-finite "
                f"{reasons[0]}", expected="finite ego poses, velocity and acceleration in the log",
                fix="fix the log, or pass --skip-bad to record such scenes and go on")
        for row, reason in zip(bad_rows, reasons):
            failures.append(Failure(stage=STAGE, item=str(log.tokens[current[row]]),
                                    error_type="InvalidTrajectoryError",
                                    reason=f"log {log.name}, frame {int(current[row])}: non-finite {reason}"))
        good = ~bad
        current, future, history, dyn = current[good], future[good], history[good], dyn[good]
    return extract_log_rows(log, current, future, history, dyn, interval_s), failures


def extract_log_rows(log: Log, current: np.ndarray, future: np.ndarray, history: np.ndarray, dyn: np.ndarray,
                     interval_s: float) -> ExpertTrajectories:
    """Assemble table rows from precomputed arrays (current (W,), future (W, n, 3), history (W, H, 3), dyn (W, 4))."""
    onehot = log.driving_command[current] if len(current) else np.zeros((0, 4), dtype=np.int64)
    return ExpertTrajectories(
        tokens=np.asarray(log.tokens[current], dtype=object),
        log_names=np.full(len(current), log.name, dtype=object),
        map_locations=np.full(len(current), log.map_location, dtype=object),
        timestamps_us=log.timestamps_us[current] if len(current) else np.zeros(0, dtype=np.int64),
        driving_command=command_index(onehot), driving_command_onehot=onehot.astype(np.int8),
        future=future, history=history, velocity=dyn[:, :2], acceleration=dyn[:, 2:4], interval_s=interval_s)


def _check_frame_spacing(log: Log, interval_s: float) -> None:
    ts = log.timestamps_us
    if len(ts) < 2:
        return
    median_s = float(np.median(np.diff(ts))) * 1e-6
    if abs(median_s - interval_s) > 0.2 * interval_s:
        logger.warning("log %s: frames are %.3f s apart (median), but the table records interval_s = %.3f s",
                       log.name, median_s, interval_s)


def _extract_task(task: _Task) -> list[_LogOutcome]:
    """Worker: extract each log of the task (module-level so process pools can pickle it)."""
    out = []
    for path in task.log_paths:
        try:
            log = read_log(path)
            table, failures = extract_log(log, task.scene_filter, task.num_poses, task.interval_s,
                                          tokens=task.tokens, skip_bad=task.skip_bad)
        except CddriveError as exc:
            if not task.skip_bad:
                raise
            out.append(_LogOutcome(path, None, (Failure.from_exception(STAGE, path, exc),)))
            continue
        out.append(_LogOutcome(path, table, tuple(failures)))
    return out


def _make_tasks(paths: Sequence[Path], scene_filter: SceneFilter, config: ExtractConfig,
                executor: ExecutorConfig) -> list[_Task]:
    """One task per log; with a token list, logs are batched so the list is shipped to workers few times."""
    tokens = frozenset(scene_filter.tokens) if scene_filter.tokens is not None else None
    bare = scene_filter.replace(tokens=None)
    if tokens is None or executor.kind == "serial" or len(tokens) < 1000:
        per_task = 1
    else:
        per_task = max(1, math.ceil(len(paths) / (executor.n_workers * 8)))
    return [_Task(tuple(str(p) for p in paths[i:i + per_task]), bare, tokens, config.num_poses,
                  config.interval_s, config.skip_bad) for i in range(0, len(paths), per_task)]


# --------------------------------------------------------------------------------------------- outputs
def is_directory_output(out: str | Path) -> bool:
    """`--out x.parquet` is a single file; anything else (e.g. `--out trajs/`) is a directory of shards."""
    return Path(out).suffix != ".parquet"


def sidecar_paths(out: str | Path) -> tuple[Path, Path]:
    """(failures file, manifest file) that belong to an extract output."""
    out = Path(out)
    if is_directory_output(out):
        return out / FAILURES_NAME, out / MANIFEST_NAME
    return out.with_name(out.stem + ".failures.parquet"), out.with_name(out.stem + ".manifest.json")


def read_extract_manifest(out: str | Path):
    """The manifest of an extract output (file or directory); MissingDataError if it has none."""
    _, manifest = sidecar_paths(out)
    return read_manifest(manifest, stage=STAGE)


def _check_replaceable(out: Path) -> None:
    if not out.exists():
        return
    if out.is_file():
        raise ConfigError(f"--out {out} is an existing file but names a directory output",
                          fix="use a .parquet name for a single file, or another directory")
    entries = list(out.iterdir())
    if entries and not (out / MANIFEST_NAME).is_file():
        raise ConfigError(f"--out {out} is a non-empty directory that is not an extract output",
                          fix="choose a new or empty directory (it is replaced as a whole)")
    if entries:
        read_manifest(out, stage=STAGE)  # refuses directories written by other stages


@contextlib.contextmanager
def _atomic_directory(out: Path):
    """Build a directory under a temporary sibling name, then swap it into place."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        yield tmp
        old = None
        if out.exists():
            old = out.with_name(f".{out.name}.old-{tmp.name}")
            out.rename(old)
        tmp.rename(out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------------- stage
def run_extract(split: Split, out: str | Path, config: ExtractConfig = ExtractConfig(), *,
                executor: ExecutorConfig = ExecutorConfig(), progress: Progress | None = None) -> ExtractResult:
    """Extract the expert trajectories of every scene of a split.

    Args:
        split: the resolved split (`pipelines.scenes.filters.resolve_split`).
        out: a `.parquet` file, or a directory for shard files (see the module docstring).
        config: the stage settings.
        executor: how to run the per-log tasks.
        progress: receives one step per log.
    Raises:
        ConfigError: num_poses > the filter's num_future_frames; an --out that cannot be replaced.
        EmptySelectionError: the split selected no scene (or no log).
        DataFormatError / MissingDataError: a bad log (unless skip_bad).
        InvalidTrajectoryError: a scene with NaN/inf poses (unless skip_bad).
    """
    t0 = time.perf_counter()
    out = Path(out)
    progress = progress or NullProgress()
    sf = split.scene_filter
    if config.num_poses > sf.num_future_frames:
        raise ConfigError(f"num_poses = {config.num_poses} but split {split.name!r} has "
                          f"num_future_frames = {sf.num_future_frames}",
                          expected=f"num_poses <= {sf.num_future_frames}",
                          fix=f"pass --num-poses {sf.num_future_frames} or less, or a filter with more future frames")
    directory = is_directory_output(out)
    if directory:
        _check_replaceable(out)
    paths = list_logs(split.log_dir, sf.log_names)
    tasks = _make_tasks(paths, sf, config, executor)
    logger.info("extract: %d logs of split %s from %s (%d tasks)", len(paths), split.name, split.log_dir, len(tasks))

    outcomes: dict[str, _LogOutcome] = {}
    progress.start(len(paths), f"extract {split.name}", unit="logs")
    try:
        with contextlib.closing(run_tasks(_extract_task, tasks, executor)) as results:
            for task, outcome in results:
                if isinstance(outcome, BaseException):
                    raise outcome
                for o in outcome:
                    outcomes[o.log_path] = o
                progress.advance(len(task.log_paths))
    finally:
        progress.stop()

    # Sorted log order, then max_scenes across logs (as NAVSIM's loader stops).
    ordered = [outcomes[str(path)] for path in paths]
    failures: list[Failure] = [f for o in ordered for f in o.failures]
    failed_logs = sum(o.table is None for o in ordered)
    tables = [o.table for o in ordered if o.table is not None and len(o.table)]
    parts: list[ExpertTrajectories] = [
        table if len(rows) == len(table) else table.take(rows)
        for table, rows in zip(tables, limit_scenes((np.arange(len(t)) for t in tables), sf))]
    if not parts:
        failed = f"; {len(failures)} input(s) failed (first: {failures[0].item}: {failures[0].reason})" \
            if failures else ""
        raise EmptySelectionError(
            f"split {split.name!r} selected no scenes in {len(paths)} log(s) under {split.log_dir}{failed}",
            expected="at least one window of num_history_frames + num_future_frames = "
                     f"{sf.num_frames} frames passing the filter (has_route={sf.has_route}, "
                     f"tokens={'all' if sf.tokens is None else len(sf.tokens)})",
            fix="check the split's tokens/log_names and that the logs are long enough, or use another split")
    table = ExpertTrajectories.concat(parts)

    failures_path, manifest_path = sidecar_paths(out)
    counts = {"scenes": len(table), "logs": len(paths), "failed_logs": failed_logs,
              "failed_scenes": len(failures) - failed_logs}
    manifest_kwargs = dict(
        inputs={"split": split.name, "split_source": split.source, "log_dir": str(split.log_dir),
                "scene_filter": {k: (len(v) if isinstance(v, tuple) and len(v) > 20 else v)
                                 for k, v in vars(sf).items()}},
        dims={"num_poses": config.num_poses, "num_history_poses": sf.num_history_frames,
              "interval_s": config.interval_s},
        counts=counts)
    if directory:
        with _atomic_directory(out) as tmp:
            files = write_trajectories(tmp, table, shard_rows=config.shard_rows)
            write_failures(tmp / FAILURES_NAME, failures)
            write_manifest(tmp, STAGE, config, **manifest_kwargs)
        files = [out / f.name for f in files]
    else:
        files = write_trajectories(out, table)
        write_failures(failures_path, failures)
        write_manifest(out.parent, STAGE, config, name=manifest_path.name, **manifest_kwargs)

    cmd_counts = {name: int((table.driving_command == i).sum()) for i, name in enumerate(COMMAND_NAMES)}
    elapsed = time.perf_counter() - t0
    logger.info("extract: %d scenes from %d logs in %.1f s (%.0f scenes/s); %d failure(s)", len(table), len(paths),
                elapsed, len(table) / max(elapsed, 1e-9), len(failures))
    return ExtractResult(out=out, files=tuple(files), failures_path=failures_path, manifest_path=manifest_path,
                         n_scenes=len(table), n_logs=len(paths), failures=tuple(failures),
                         command_counts=cmd_counts, elapsed_s=elapsed)


__all__ = ["ExtractConfig", "ExtractResult", "run_extract", "extract_log", "window_trajectories",
           "is_directory_output", "sidecar_paths", "read_extract_manifest", "STAGE"]
