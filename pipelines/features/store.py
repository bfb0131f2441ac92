"""The feature store on disk: one Arrow IPC shard per log, one row per scene, tensors as compressed cells.

Layout of a store directory:

    manifest.json            stage "cache-features", format, the feature config and its hash, vocabulary hash,
                             the targets' manifest (benchmark, K, metric names), resolved camera mode, counts
    shards/<log>.arrow       one row per scene (schema SCHEMA below), written atomically
    failures.parquet         scenes skipped (--skip-missing) or without PDM targets, with reasons
    summary.csv / .md        the summary table of the last run

Every tensor cell is its raw bytes compressed on its own (zstd by default: a random-access read of one scene
decompresses only that scene's cells) inside an uncompressed IPC file that readers memory-map. A shard is
committed by the atomic rename of its file; a rerun skips logs whose shard exists and opens.

Row schema (n poses, A agents, K vocabulary entries, M PDM columns; shapes as stored, C-order):
    token, log_name           string
    status                    8 x float32          command one-hot (4), (vx, vy) m/s, (ax, ay) m/s^2, ego frame
    trajectory                n*3 x float64        expert future poses (x, y, heading), current rear-axle frame
    lidar                     256 x 256 uint8      clipped point counts (0..5), [x bin, y bin], [-32, 32) m
    bev, future_bev           128 x 256 uint8      class ids (BEV_CLASSES), [x bin from 0 m, y bin from -32 m]
    future_anchor             int32                vocabulary entry whose 4 s ego box future_bev shows
    agent_states              A*5 x float32        (x, y, heading, length, width), nearest first, zero-padded
    agent_valid               A x bool
    pdm                       K x M float32        targets of every vocabulary entry (columns: pdm_metric_names)
    pdm_valid                 bool                 False where the scene had no targets (--skip-missing)
    camera                    256 x 1024 x 3 uint8 (raw) or a JPEG of it; null without cameras
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import DataFormatError

STAGE = "cache-features"
FORMAT = "cddrive-feature-store/1"
SHARDS_DIR = "shards"
SHARD_SUFFIX = ".arrow"
CAMERA_SHAPE = (256, 1024, 3)


def schema(num_poses: int, num_agents: int) -> pa.Schema:
    return pa.schema([
        ("token", pa.string()), ("log_name", pa.string()),
        ("status", pa.list_(pa.float32(), 8)),
        ("trajectory", pa.list_(pa.float64(), num_poses * 3)),
        ("lidar", pa.binary()), ("bev", pa.binary()), ("future_bev", pa.binary()),
        ("future_anchor", pa.int32()),
        ("agent_states", pa.list_(pa.float32(), num_agents * 5)),
        ("agent_valid", pa.list_(pa.bool_(), num_agents)),
        ("pdm", pa.binary()), ("pdm_valid", pa.bool_()),
        ("camera", pa.binary()),
    ])


class CellCodec:
    """Compress / decompress one tensor cell (raw C-order bytes) with a pyarrow codec, or store it as is."""

    def __init__(self, name: str):
        self.name = name
        self._codec = None if name == "none" else pa.Codec(name)

    def encode(self, array: np.ndarray) -> bytes:
        raw = np.ascontiguousarray(array).tobytes()
        return raw if self._codec is None else self._codec.compress(raw, asbytes=True)

    def decode(self, blob, shape: tuple[int, ...], dtype) -> np.ndarray:
        n = int(np.prod(shape)) * np.dtype(dtype).itemsize
        if self._codec is not None:
            blob = self._codec.decompress(blob, decompressed_size=n)
        arr = np.frombuffer(blob, dtype=dtype)
        if arr.size * arr.itemsize != n:
            raise DataFormatError(f"feature cell has {arr.size * arr.itemsize} bytes", expected=f"{n} for {shape}")
        return arr.reshape(shape)


def shard_path(store_dir: str | Path, log_name: str) -> Path:
    return Path(store_dir) / SHARDS_DIR / f"{log_name}{SHARD_SUFFIX}"


def write_shard(path: Path, columns: dict[str, list], shard_schema: pa.Schema, codec: str) -> Path:
    """Write one log's rows atomically (IPC file with format/codec metadata)."""
    meta = {b"format": FORMAT.encode(), b"codec": codec.encode()}
    table = pa.table({f.name: pa.array(columns[f.name], type=f.type) for f in shard_schema},
                     schema=shard_schema.with_metadata(meta))
    with atomic_path(path) as tmp:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, table.schema) as writer:
            writer.write_table(table)
    return path


def shard_done(path: Path) -> bool:
    """Whether a committed, readable shard of this format exists at `path`."""
    if not path.is_file():
        return False
    try:
        with pa.memory_map(str(path)) as src:
            meta = ipc.open_file(src).schema.metadata or {}
    except (pa.ArrowInvalid, OSError):
        return False
    return meta.get(b"format") == FORMAT.encode()


def shard_rows(path: Path) -> int:
    """Rows (scenes) of a committed shard, from its record batches (no cell is read)."""
    with pa.memory_map(str(path)) as src:
        reader = ipc.open_file(src)
        return sum(reader.get_batch(i).num_rows for i in range(reader.num_record_batches))


def shard_tokens(path: Path) -> list[str]:
    """Scene tokens of a shard, in row order."""
    with pa.memory_map(str(path)) as src:
        return ipc.open_file(src).read_all().column("token").to_pylist()


@dataclass
class ShardReader:
    """A memory-mapped shard: per-row access to its cells without reading the others.

    Attributes:
        tokens: (R,) scene tokens in row order.
    """

    path: Path

    def __post_init__(self) -> None:
        try:
            self._source = pa.memory_map(str(self.path))
            reader = ipc.open_file(self._source)
            self.table = reader.read_all()
        except (pa.ArrowInvalid, OSError) as exc:
            raise DataFormatError(f"feature shard {self.path} is not an Arrow IPC file: {exc}",
                                  fix="delete it and rerun `cddrive cache-features` (the log is rebuilt)") from exc
        meta = self.table.schema.metadata or {}
        if meta.get(b"format") != FORMAT.encode():
            raise DataFormatError(f"feature shard {self.path} has format {meta.get(b'format')!r}",
                                  expected=FORMAT, fix="rebuild the store with this cddrive version")
        self.codec = CellCodec(meta.get(b"codec", b"none").decode())
        self.tokens = self.table.column("token").to_pylist()
        self._binary = {}
        for name in ("lidar", "bev", "future_bev", "pdm", "camera"):
            col = self.table.column(name).combine_chunks()
            offsets = np.frombuffer(col.buffers()[1], dtype=np.int32)[col.offset:col.offset + len(col) + 1]
            data = col.buffers()[2]
            valid = col.is_valid().to_numpy(zero_copy_only=False)
            self._binary[name] = (offsets, memoryview(data) if data is not None else memoryview(b""), valid)
        self._fixed = {}
        for name in ("status", "trajectory", "agent_states", "agent_valid"):
            col = self.table.column(name).combine_chunks()
            width = col.type.list_size
            values = col.flatten().to_numpy(zero_copy_only=False)
            self._fixed[name] = values.reshape(len(col), width)
        self.future_anchor = self.table.column("future_anchor").to_numpy()
        self.pdm_valid = self.table.column("pdm_valid").to_numpy(zero_copy_only=False)

    def __len__(self) -> int:
        return len(self.tokens)

    def blob(self, name: str, row: int):
        offsets, data, valid = self._binary[name]
        if not valid[row]:
            return None
        return data[offsets[row]:offsets[row + 1]]

    def cell(self, name: str, row: int, shape: tuple[int, ...], dtype) -> np.ndarray | None:
        blob = self.blob(name, row)
        return None if blob is None else self.codec.decode(blob, shape, dtype)

    def fixed(self, name: str, row: int) -> np.ndarray:
        return self._fixed[name][row]
