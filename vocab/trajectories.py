"""The expert-trajectory table: one row per NAVSIM scene token, as Parquet.

What a row holds (navsim-data.md section 3): the scene's expert ("human") future trajectory as
NAVSIM's `Scene.get_future_trajectory(num_poses)` computes it, i.e. the logged global rear-axle poses of
the `num_poses` frames after the current one, expressed in the current rear-axle frame (x forward,
y left, heading wrapped to (-pi, pi]); the origin is not included. Also the history poses as
`Scene.get_history_trajectory()` gives them (relative to the current frame, last = (0, 0, 0)), the
current frame's ego velocity and acceleration (in its own ego frame), its driving command, and the
scene's log name, map location and timestamp.

Parquet schema, version 1 (`SCHEMA_VERSION`; stored in the file's key-value metadata under
`cddrive.schema` = "expert_trajectories" and `cddrive.schema_version`, together with
`cddrive.num_poses`, `cddrive.num_history_poses` and `cddrive.interval_s`):

    column                  arrow type                                      meaning
    token                   string                                          scene token (current frame), unique
    log_name                string                                          log file stem
    map_location            string                                          one of the 4 nuPlan cities
    timestamp_us            int64                                           current frame, microseconds
    driving_command         int8                                            0 left, 1 straight, 2 right, 3 unknown
    driving_command_onehot  fixed_size_list<int8>[4]                        as in the log (OpenScene order)
    future_poses            fixed_size_list<fixed_size_list<double>[3]>[n]  (n, 3) x m, y m, heading rad
    history_poses           fixed_size_list<fixed_size_list<double>[3]>[H]  (H, 3), last row (0, 0, 0)
    ego_velocity            fixed_size_list<double>[2]                      vx, vy m/s (ego frame)
    ego_acceleration        fixed_size_list<double>[2]                      ax, ay m/s^2 (ego frame)
    num_poses               int16                                           n (same on every row)
    interval_s              double                                          pose interval (0.5 s in NAVSIM)

No column may hold nulls. The poses are stored as nested fixed-size lists so the file states its own
shape; `read_trajectories` returns them as (N, n, 3) arrays. A table is either one file or a directory
of shard files `part-#####.parquet` that share the sampling (see `write_trajectories`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import DataFormatError, InvalidTrajectoryError, MissingDataError

logger = logging.getLogger(__name__)

SCHEMA_NAME = "expert_trajectories"
SCHEMA_VERSION = 1
SHARD_GLOB = "part-*.parquet"
#: Driving-command index order (OpenScene's one-hot order).
COMMAND_NAMES = ("left", "straight", "right", "unknown")
UNKNOWN_COMMAND = 3

_META_SCHEMA = b"cddrive.schema"
_META_VERSION = b"cddrive.schema_version"
_META_NUM_POSES = b"cddrive.num_poses"
_META_NUM_HISTORY = b"cddrive.num_history_poses"
_META_INTERVAL = b"cddrive.interval_s"


def arrow_schema(num_poses: int, num_history_poses: int, interval_s: float) -> pa.Schema:
    """The Arrow schema (with file metadata) of a table with this sampling."""
    pose = pa.list_(pa.float64(), 3)
    meta = {_META_SCHEMA: SCHEMA_NAME.encode(), _META_VERSION: str(SCHEMA_VERSION).encode(),
            _META_NUM_POSES: str(int(num_poses)).encode(), _META_NUM_HISTORY: str(int(num_history_poses)).encode(),
            _META_INTERVAL: repr(float(interval_s)).encode()}
    return pa.schema([
        pa.field("token", pa.string(), nullable=False),
        pa.field("log_name", pa.string(), nullable=False),
        pa.field("map_location", pa.string(), nullable=False),
        pa.field("timestamp_us", pa.int64(), nullable=False),
        pa.field("driving_command", pa.int8(), nullable=False),
        pa.field("driving_command_onehot", pa.list_(pa.int8(), 4), nullable=False),
        pa.field("future_poses", pa.list_(pose, int(num_poses)), nullable=False),
        pa.field("history_poses", pa.list_(pose, int(num_history_poses)), nullable=False),
        pa.field("ego_velocity", pa.list_(pa.float64(), 2), nullable=False),
        pa.field("ego_acceleration", pa.list_(pa.float64(), 2), nullable=False),
        pa.field("num_poses", pa.int16(), nullable=False),
        pa.field("interval_s", pa.float64(), nullable=False),
    ], metadata=meta)


def command_index(onehot: np.ndarray) -> np.ndarray:
    """Driving-command index of OpenScene one-hot vectors.

    Args:
        onehot: (..., 4) int one-hot (left, straight, right, unknown).
    Returns:
        (...) int8 index of the set entry; 3 (unknown) where no entry is set.
    """
    onehot = np.asarray(onehot)
    idx = np.argmax(onehot, axis=-1).astype(np.int8)
    return np.where(onehot.max(axis=-1) > 0, idx, np.int8(UNKNOWN_COMMAND)).astype(np.int8)


@dataclass(frozen=True, eq=False)
class ExpertTrajectories:
    """The expert-trajectory table in memory, struct-of-arrays (N rows).

    tokens, log_names, map_locations: (N,) object arrays of str.
    timestamps_us: (N,) int64. driving_command: (N,) int8 index 0..3. driving_command_onehot: (N, 4) int8.
    future: (N, n, 3) float64 local (x m, y m, heading rad) at interval_s, 2 * interval_s, ... .
    history: (N, H, 3) float64 local poses, last = (0, 0, 0).
    velocity, acceleration: (N, 2) float64 in the current frame's ego axes.
    interval_s: the pose interval in seconds.

    Construction validates shapes and finiteness (InvalidTrajectoryError naming the first bad token).
    """

    tokens: np.ndarray
    log_names: np.ndarray
    map_locations: np.ndarray
    timestamps_us: np.ndarray
    driving_command: np.ndarray
    driving_command_onehot: np.ndarray
    future: np.ndarray
    history: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    interval_s: float = 0.5

    def __post_init__(self) -> None:
        n_rows = len(self.tokens)
        fut, hist = np.asarray(self.future), np.asarray(self.history)
        if fut.ndim != 3 or fut.shape[0] != n_rows or fut.shape[2] != 3:
            raise InvalidTrajectoryError(f"future poses have shape {fut.shape} for {n_rows} tokens",
                                         expected=f"({n_rows}, num_poses, 3) (x, y, heading)")
        if hist.ndim != 3 or hist.shape[0] != n_rows or hist.shape[2] != 3:
            raise InvalidTrajectoryError(f"history poses have shape {hist.shape} for {n_rows} tokens",
                                         expected=f"({n_rows}, num_history_poses, 3)")
        for name, shape in (("log_names", (n_rows,)), ("map_locations", (n_rows,)), ("timestamps_us", (n_rows,)),
                            ("driving_command", (n_rows,)), ("driving_command_onehot", (n_rows, 4)),
                            ("velocity", (n_rows, 2)), ("acceleration", (n_rows, 2))):
            have = np.shape(getattr(self, name))
            if have != shape:
                raise InvalidTrajectoryError(f"{name} has shape {have}", expected=f"{shape} for {n_rows} tokens")
        if not (self.interval_s > 0 and np.isfinite(self.interval_s)):
            raise InvalidTrajectoryError(f"interval_s = {self.interval_s}", expected="a positive number of seconds")
        bad = first_nonfinite_row(fut, hist, self.velocity, self.acceleration)
        if bad is not None:
            row, what = bad
            raise InvalidTrajectoryError(
                f"scene {self.tokens[row]} (log {self.log_names[row]}) has non-finite {what}",
                expected="finite poses, velocity and acceleration",
                fix="fix or drop this scene (cddrive extract --skip-bad records such scenes instead of failing)")
        cmd = np.asarray(self.driving_command)
        if cmd.size and (cmd.min() < 0 or cmd.max() > 3):
            row = int(np.flatnonzero((cmd < 0) | (cmd > 3))[0])
            raise InvalidTrajectoryError(f"scene {self.tokens[row]} has driving command {cmd[row]}",
                                         expected="an index 0..3 (left, straight, right, unknown)")

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def num_poses(self) -> int:
        return int(self.future.shape[1])

    @property
    def num_history_poses(self) -> int:
        return int(self.history.shape[1])

    def take(self, index: np.ndarray) -> "ExpertTrajectories":
        """Rows `index` ((M,) int indices or (N,) bool mask) as a new table."""
        return ExpertTrajectories(
            tokens=self.tokens[index], log_names=self.log_names[index], map_locations=self.map_locations[index],
            timestamps_us=self.timestamps_us[index], driving_command=self.driving_command[index],
            driving_command_onehot=self.driving_command_onehot[index], future=self.future[index],
            history=self.history[index], velocity=self.velocity[index], acceleration=self.acceleration[index],
            interval_s=self.interval_s)

    @staticmethod
    def concat(parts: Sequence["ExpertTrajectories"]) -> "ExpertTrajectories":
        """Rows of several tables with the same sampling, in order."""
        if not parts:
            raise ValueError("concat needs at least one table")
        first = parts[0]
        for p in parts[1:]:
            if (p.num_poses, p.num_history_poses, p.interval_s) != (first.num_poses, first.num_history_poses,
                                                                   first.interval_s):
                raise DataFormatError(
                    f"tables with sampling (n={p.num_poses}, H={p.num_history_poses}, dt={p.interval_s}) "
                    f"and (n={first.num_poses}, H={first.num_history_poses}, dt={first.interval_s})",
                    expected="the same sampling in every part", fix="extract all parts with the same flags")
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return ExpertTrajectories(
            tokens=cat("tokens"), log_names=cat("log_names"), map_locations=cat("map_locations"),
            timestamps_us=cat("timestamps_us"), driving_command=cat("driving_command"),
            driving_command_onehot=cat("driving_command_onehot"), future=cat("future"), history=cat("history"),
            velocity=cat("velocity"), acceleration=cat("acceleration"), interval_s=first.interval_s)


def first_nonfinite_row(*arrays: np.ndarray) -> tuple[int, str] | None:
    """The first row (over axis 0) where any array holds NaN/inf, and which array it was.

    Args:
        arrays: (N, ...) float arrays with the same N, in the order
            future poses, history poses, velocity, acceleration (names used in the answer).
    Returns:
        (row, what) or None when everything is finite.
    """
    names = ("future poses", "history poses", "velocity", "acceleration")
    best: tuple[int, str] | None = None
    for name, arr in zip(names, arrays):
        arr = np.asarray(arr, dtype=np.float64)
        ok = np.isfinite(arr.reshape(arr.shape[0], int(np.prod(arr.shape[1:])))).all(axis=1)
        if not ok.all():
            row = int(np.flatnonzero(~ok)[0])
            if best is None or row < best[0]:
                best = (row, name)
    return best


def nonfinite_rows(future: np.ndarray, history: np.ndarray, velocity: np.ndarray,
                   acceleration: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Which rows hold NaN/inf, with a reason per bad row.

    Args:
        future: (N, n, 3); history: (N, H, 3); velocity, acceleration: (N, 2).
    Returns:
        bad: (N,) bool; reasons: one str per bad row (in row order) naming the fields that are not finite.
    """
    checks = [("future poses", future), ("history poses", history), ("velocity", velocity),
              ("acceleration", acceleration)]
    oks = [np.isfinite(np.asarray(a, dtype=np.float64).reshape(len(a), int(np.prod(np.shape(a)[1:])))).all(axis=1)
           for _, a in checks]
    bad = ~np.logical_and.reduce(oks)
    reasons = [", ".join(name for (name, _), ok in zip(checks, oks) if not ok[row]) for row in np.flatnonzero(bad)]
    return bad, reasons


def _check_unique(tokens: np.ndarray, where: str) -> None:
    uniq, counts = np.unique(tokens.astype(str), return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1]
        raise DataFormatError(f"{where} holds {int((counts > 1).sum())} duplicated scene tokens (e.g. {dup[0]})",
                              expected="one row per scene token",
                              fix="extract each log once (check the split's log_names for duplicates)")


def to_arrow(table: ExpertTrajectories) -> pa.Table:
    """The Arrow table (with schema metadata) of an `ExpertTrajectories`."""
    n_rows, n, h = len(table), table.num_poses, table.num_history_poses
    schema = arrow_schema(n, h, table.interval_s)

    def fixed(arr: np.ndarray, dtype: pa.DataType, *sizes: int) -> pa.Array:
        out = pa.array(np.ascontiguousarray(arr).reshape(-1), type=dtype)
        for size in reversed(sizes):
            out = pa.FixedSizeListArray.from_arrays(out, size)
        return out

    columns = [
        pa.array(table.tokens.astype(str), type=pa.string()),
        pa.array(table.log_names.astype(str), type=pa.string()),
        pa.array(table.map_locations.astype(str), type=pa.string()),
        pa.array(np.asarray(table.timestamps_us, dtype=np.int64)),
        pa.array(np.asarray(table.driving_command, dtype=np.int8)),
        fixed(np.asarray(table.driving_command_onehot, dtype=np.int8), pa.int8(), 4),
        fixed(np.asarray(table.future, dtype=np.float64), pa.float64(), n, 3),
        fixed(np.asarray(table.history, dtype=np.float64), pa.float64(), h, 3),
        fixed(np.asarray(table.velocity, dtype=np.float64), pa.float64(), 2),
        fixed(np.asarray(table.acceleration, dtype=np.float64), pa.float64(), 2),
        pa.array(np.full(n_rows, n, dtype=np.int16)),
        pa.array(np.full(n_rows, table.interval_s, dtype=np.float64)),
    ]
    return pa.Table.from_arrays(columns, schema=schema)


def write_trajectories(path: str | Path, table: ExpertTrajectories, *, shard_rows: int | None = None) -> list[Path]:
    """Write the table as one Parquet file, or as shards `part-#####.parquet` into a directory.

    Args:
        path: a `.parquet` file, or a directory (created) when `shard_rows` is given.
        table: the rows (validated on construction; tokens must be unique).
        shard_rows: rows per shard file in directory mode; None writes the single file `path`.
    Returns:
        The written file paths. Each file is written atomically (temporary sibling + rename).
    """
    path = Path(path)
    _check_unique(table.tokens, "the table to write")
    if shard_rows is None:
        with atomic_path(path) as tmp:
            pq.write_table(to_arrow(table), tmp, compression="zstd")
        return [path]
    if shard_rows <= 0:
        raise ValueError(f"shard_rows = {shard_rows}, expected a positive count")
    path.mkdir(parents=True, exist_ok=True)
    out = []
    starts = range(0, max(len(table), 1), shard_rows)
    for i, start in enumerate(starts):
        part = table.take(np.arange(start, min(start + shard_rows, len(table))))
        target = path / f"part-{i:05d}.parquet"
        with atomic_path(target) as tmp:
            pq.write_table(to_arrow(part), tmp, compression="zstd")
        out.append(target)
    return out


def table_files(path: str | Path) -> list[Path]:
    """The Parquet files of a table: the file itself, or a directory's `part-*.parquet` shards (sorted)."""
    path = Path(path)
    if path.is_file():
        return [path]
    if path.is_dir():
        files = sorted(path.glob(SHARD_GLOB))
        if not files:
            raise MissingDataError(f"directory {path} holds no {SHARD_GLOB} shard files",
                                   fix="point at the output of `cddrive extract` (a .parquet file or its directory)")
        return files
    raise MissingDataError(f"expert-trajectory table {path} does not exist",
                           fix="run `cddrive extract --out <path>` first, or check the path")


def _metadata_int(meta: dict[bytes, bytes], key: bytes, path: Path) -> int:
    try:
        return int(meta[key])
    except (KeyError, ValueError) as exc:
        raise DataFormatError(f"{path}: file metadata {key.decode()!r} is missing or not an integer",
                              fix="re-extract the table with `cddrive extract`") from exc


def _check_metadata(path: Path, schema: pa.Schema) -> tuple[int, int, float]:
    meta = schema.metadata or {}
    if meta.get(_META_SCHEMA) != SCHEMA_NAME.encode():
        raise DataFormatError(f"{path} is not a cddrive expert-trajectory table "
                              f"(metadata cddrive.schema = {meta.get(_META_SCHEMA)!r})",
                              expected=f"cddrive.schema = {SCHEMA_NAME!r}",
                              fix="point at a file written by `cddrive extract`")
    version = _metadata_int(meta, _META_VERSION, path)
    if version != SCHEMA_VERSION:
        raise DataFormatError(f"{path} has schema version {version}", expected=f"version {SCHEMA_VERSION}",
                              fix="re-extract the table with this cddrive version")
    n = _metadata_int(meta, _META_NUM_POSES, path)
    h = _metadata_int(meta, _META_NUM_HISTORY, path)
    try:
        dt = float(meta[_META_INTERVAL])
    except (KeyError, ValueError) as exc:
        raise DataFormatError(f"{path}: file metadata 'cddrive.interval_s' is missing or not a number") from exc
    want = arrow_schema(n, h, dt)
    for field in want:
        if field.name not in schema.names:
            raise DataFormatError(f"{path} lacks column {field.name!r}", expected=f"the columns {want.names}",
                                  fix="re-extract the table with `cddrive extract`")
        have = schema.field(field.name).type
        if have != field.type:
            raise InvalidTrajectoryError(f"{path}: column {field.name!r} has type {have}",
                                         expected=f"{field.type} (num_poses = {n}, history = {h})",
                                         fix="re-extract the table with `cddrive extract`")
    return n, h, dt


def _fixed_to_numpy(column: pa.ChunkedArray, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    arr = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    for _ in shape[1:]:
        arr = arr.flatten()
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=dtype).reshape(shape)


def _read_file(path: Path) -> ExpertTrajectories:
    try:
        pf = pq.ParquetFile(path)
        schema = pf.schema_arrow
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataFormatError(f"{path} is not a readable Parquet file: {exc}",
                              fix="re-run `cddrive extract`; an interrupted run never leaves partial files") from exc
    n, h, dt = _check_metadata(path, schema)
    table = pf.read()
    for name in table.column_names:
        if table.column(name).null_count:
            raise InvalidTrajectoryError(f"{path}: column {name!r} holds {table.column(name).null_count} nulls",
                                         expected="no nulls")
    rows = table.num_rows
    num_poses = table.column("num_poses").to_numpy()
    if rows and (num_poses != n).any():
        row = int(np.flatnonzero(num_poses != n)[0])
        raise InvalidTrajectoryError(f"{path}: scene {table.column('token')[row]} has num_poses {num_poses[row]}",
                                     expected=f"{n} (the file's cddrive.num_poses)")
    out = ExpertTrajectories(
        tokens=np.asarray(table.column("token").to_pylist(), dtype=object),
        log_names=np.asarray(table.column("log_name").to_pylist(), dtype=object),
        map_locations=np.asarray(table.column("map_location").to_pylist(), dtype=object),
        timestamps_us=table.column("timestamp_us").to_numpy().astype(np.int64),
        driving_command=table.column("driving_command").to_numpy().astype(np.int8),
        driving_command_onehot=_fixed_to_numpy(table.column("driving_command_onehot"), (rows, 4), np.int8),
        future=_fixed_to_numpy(table.column("future_poses"), (rows, n, 3), np.float64),
        history=_fixed_to_numpy(table.column("history_poses"), (rows, h, 3), np.float64),
        velocity=_fixed_to_numpy(table.column("ego_velocity"), (rows, 2), np.float64),
        acceleration=_fixed_to_numpy(table.column("ego_acceleration"), (rows, 2), np.float64),
        interval_s=dt,
    )
    return out


def read_trajectories(path: str | Path) -> ExpertTrajectories:
    """Read and validate an expert-trajectory table (a file or a directory of shards).

    Raises:
        MissingDataError: no such file/directory, or a directory without shards.
        DataFormatError: not a cddrive table, another schema version, missing columns, shards with
            different sampling, duplicated tokens.
        InvalidTrajectoryError: mis-shaped pose columns, nulls, NaN/inf values (naming the scene token).
    """
    files = table_files(path)
    parts = [_read_file(f) for f in files]
    table = ExpertTrajectories.concat(parts)
    _check_unique(table.tokens, str(path))
    logger.info("read %d expert trajectories (n=%d, dt=%.3g s) from %d file(s) at %s", len(table),
                table.num_poses, table.interval_s, len(files), path)
    return table


__all__ = ["ExpertTrajectories", "SCHEMA_VERSION", "SCHEMA_NAME", "COMMAND_NAMES", "arrow_schema", "command_index",
           "to_arrow", "write_trajectories", "read_trajectories", "table_files", "nonfinite_rows",
           "first_nonfinite_row"]
