"""The metric cache on disk: ScoringContexts as Arrow IPC shards (one per log), no pickles.

Layout of a cache directory:

    manifest.json                        stage "metric-cache", dims {benchmark, format, pdm_closed_memory,
                                         content_key}, counts
    shards/<log_name>.scenes.arrow       one row per scene: scalars and list columns (flattened arrays)
    shards/<log_name>.<hash>.polys.arrow the shard's polygon pool (WKB, de-duplicated across its scenes)
    failures.parquet                     scenes / logs that could not be cached, with reasons

Every array of a ScoringContext is stored as a flat Arrow list column plus the shapes it needs (rows of
3, 5, 11 ...); polygons (drivable map and red lights) are indices into the shard's pool, so the map of a
log is stored once, not once per scene. A shard is committed by the atomic rename of its scenes file,
which names its pool by content hash: a crash never leaves a scenes file pointing at a half-written pool.
The manifest names the benchmark version, the format and PDM-Closed's memory setting: a v1 cache opened as v2,
or a "per-scene" cache opened as "navsim", raises ManifestMismatchError.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.ipc as ipc
import shapely

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import DataFormatError, ManifestMismatchError, MissingDataError
from pipelines.core.manifest import read_manifest, write_manifest

from .context import STATE_SIZE, SceneType, ScoringContext

STAGE = "metric-cache"
#: /2: float32-rounded ego dynamics (NAVSIM's EgoStatus), PDM-Closed's collided set and knife-edge flag
FORMAT = "cddrive-metric-cache/2"
SHARDS_DIR = "shards"
SCENES_SUFFIX = ".scenes.arrow"

_F64 = pa.list_(pa.float64())
_I64 = pa.list_(pa.int64())
_I32 = pa.list_(pa.int32())
_STR = pa.list_(pa.string())
SCHEMA = pa.schema([
    ("token", pa.string()), ("log_name", pa.string()), ("map_location", pa.string()),
    ("version", pa.string()), ("scene_type", pa.int8()), ("t0_us", pa.int64()),
    ("num_obs_steps", pa.int32()),
    ("initial_state", _F64), ("pdm_closed_poses", _F64), ("centerline", _F64),
    ("route_lane_ids", _STR),
    ("map_poly", _I32), ("map_types", _I32), ("map_tokens", _STR),
    ("obj_step", _I32), ("obj_track", _I32), ("obj_box", _F64),
    ("track_tokens", _STR), ("track_is_agent", pa.list_(pa.bool_())), ("track_velocity", _F64),
    ("track_type", _STR),
    ("red_step", _I32), ("red_lane_connector", _STR), ("red_poly", _I32),
    ("past_times_us", _I64), ("past_states", _F64),
    ("human_future", _F64),
    ("pdm_closed_collided", _STR), ("pdm_closed_unstable", pa.bool_()),
])
POOL_SCHEMA = pa.schema([("wkb", pa.binary())])


def shard_name(log_name: str) -> str:
    return f"{log_name}{SCENES_SUFFIX}"


def shard_path(cache_dir: str | Path, log_name: str) -> Path:
    return Path(cache_dir) / SHARDS_DIR / shard_name(log_name)


def shard_done(cache_dir: str | Path, log_name: str) -> bool:
    """Whether a committed shard exists for the log (its scenes file and the pool it names)."""
    path = shard_path(cache_dir, log_name)
    if not path.is_file():
        return False
    try:
        pool = _pool_name(path)
    except DataFormatError:
        return False
    return (path.parent / pool).is_file()


def _pool_name(path: Path) -> str:
    try:
        with pa.memory_map(str(path)) as src:
            meta = ipc.open_file(src).schema.metadata or {}
    except (pa.ArrowInvalid, OSError) as exc:
        raise DataFormatError(f"metric-cache shard {path} is not an Arrow IPC file: {exc}",
                              fix="delete the shard and rerun `cddrive cache-metrics` (it is rebuilt)") from exc
    name = meta.get(b"pool")
    if not name:
        raise DataFormatError(f"metric-cache shard {path} names no polygon pool",
                              fix="delete the shard and rerun `cddrive cache-metrics`")
    return name.decode()


def write_shard(cache_dir: str | Path, log_name: str, contexts: Sequence[ScoringContext]) -> Path:
    """Write one log's contexts (atomically: pool first, then the scenes file that names it).

    Returns:
        The scenes file path.
    """
    shards = Path(cache_dir) / SHARDS_DIR
    shards.mkdir(parents=True, exist_ok=True)
    pool: dict[bytes, int] = {}

    def ids(polys: np.ndarray) -> list[int]:
        if len(polys) == 0:
            return []
        out = []
        for w in shapely.to_wkb(np.asarray(polys, dtype=object)):
            out.append(pool.setdefault(w, len(pool)))
        return out

    cols: dict[str, list] = {name: [] for name in SCHEMA.names}
    for ctx in contexts:
        cols["token"].append(ctx.token)
        cols["log_name"].append(ctx.log_name)
        cols["map_location"].append(ctx.map_location)
        cols["version"].append(ctx.version)
        cols["scene_type"].append(int(ctx.scene_type))
        cols["t0_us"].append(int(ctx.t0_us))
        cols["num_obs_steps"].append(int(ctx.num_obs_steps))
        cols["initial_state"].append(np.asarray(ctx.initial_state, np.float64).ravel())
        cols["pdm_closed_poses"].append(np.asarray(ctx.pdm_closed_poses, np.float64).ravel())
        cols["centerline"].append(np.asarray(ctx.centerline, np.float64).ravel())
        cols["route_lane_ids"].append([str(x) for x in ctx.route_lane_ids])
        cols["map_poly"].append(ids(ctx.map_polygons))
        cols["map_types"].append(np.asarray(ctx.map_types, np.int32))
        cols["map_tokens"].append([str(x) for x in ctx.map_tokens])
        cols["obj_step"].append(np.asarray(ctx.obj_step, np.int32))
        cols["obj_track"].append(np.asarray(ctx.obj_track, np.int32))
        cols["obj_box"].append(np.asarray(ctx.obj_box, np.float64).ravel())
        cols["track_tokens"].append([str(x) for x in ctx.track_tokens])
        cols["track_is_agent"].append(np.asarray(ctx.track_is_agent, bool))
        cols["track_velocity"].append(np.asarray(ctx.track_velocity, np.float64).ravel())
        cols["track_type"].append([str(x) for x in ctx.track_type])
        cols["red_step"].append(np.asarray(ctx.red_step, np.int32))
        cols["red_lane_connector"].append([str(x) for x in ctx.red_lane_connector])
        cols["red_poly"].append(ids(ctx.red_polygons))
        cols["past_times_us"].append(np.asarray(ctx.past_times_us, np.int64))
        cols["past_states"].append(np.asarray(ctx.past_states, np.float64).ravel())
        cols["human_future"].append(None if ctx.human_future is None
                                    else np.asarray(ctx.human_future, np.float64).ravel())
        cols["pdm_closed_collided"].append([str(x) for x in ctx.pdm_closed_collided])
        cols["pdm_closed_unstable"].append(bool(ctx.pdm_closed_unstable))

    wkbs = list(pool)
    digest = hashlib.sha256(b"".join(len(w).to_bytes(4, "little") + w for w in wkbs)).hexdigest()[:12]
    pool_file = f"{log_name}.{digest}.polys.arrow"
    pool_table = pa.table({"wkb": pa.array(wkbs, type=pa.binary())}, schema=POOL_SCHEMA)
    if not (shards / pool_file).is_file():
        with atomic_path(shards / pool_file) as tmp:
            with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, POOL_SCHEMA) as writer:
                writer.write_table(pool_table)
    schema = SCHEMA.with_metadata({b"pool": pool_file.encode(), b"format": FORMAT.encode()})
    table = pa.table({n: pa.array(cols[n], type=SCHEMA.field(n).type) for n in SCHEMA.names}, schema=schema)
    target = shards / shard_name(log_name)
    with atomic_path(target) as tmp:
        with pa.OSFile(str(tmp), "wb") as sink, ipc.new_file(sink, schema) as writer:
            writer.write_table(table)
    for stale in shards.glob(f"{log_name}.*.polys.arrow"):
        if stale.name != pool_file and stale.name.count(".") == pool_file.count("."):
            stale.unlink(missing_ok=True)
    return target


def _list_np(col: pa.ListArray, i: int, dtype) -> np.ndarray:
    return col[i].values.to_numpy(zero_copy_only=False).astype(dtype, copy=False) if col[i].is_valid else None


class Shard:
    """A loaded shard: its Arrow table and decoded polygon pool; contexts are decoded per row on demand."""

    def __init__(self, path: Path):
        self.path = path
        pool_file = path.parent / _pool_name(path)
        if not pool_file.is_file():
            raise MissingDataError(f"metric-cache shard {path} names a missing polygon pool {pool_file.name}",
                                   fix="rerun `cddrive cache-metrics --overwrite` for this log")
        with pa.memory_map(str(path)) as src:
            self.table = ipc.open_file(src).read_all()
        with pa.memory_map(str(pool_file)) as src:
            wkb = ipc.open_file(src).read_all().column("wkb").to_numpy(zero_copy_only=False)
        self.pool = shapely.from_wkb(wkb) if len(wkb) else np.zeros(0, dtype=object)
        self.tokens = self.table.column("token").to_pylist()
        self._cols = {n: self.table.column(n).combine_chunks() for n in SCHEMA.names}

    def __len__(self) -> int:
        return len(self.tokens)

    def context(self, i: int) -> ScoringContext:
        c = self._cols

        def f64(name: str, width: int) -> np.ndarray:
            return c[name][i].values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, width)

        def i64(name: str) -> np.ndarray:
            return c[name][i].values.to_numpy(zero_copy_only=False).astype(np.int64)

        def strs(name: str) -> np.ndarray:
            return np.array(c[name][i].values.to_pylist(), dtype=object)

        def polys(name: str) -> np.ndarray:
            idx = i64(name)
            return self.pool[idx] if len(idx) else np.zeros(0, dtype=object)

        hf = c["human_future"][i]
        human = None if not hf.is_valid else hf.values.to_numpy(zero_copy_only=False).reshape(-1, 3)
        return ScoringContext(
            version=c["version"][i].as_py(), token=c["token"][i].as_py(), log_name=c["log_name"][i].as_py(),
            map_location=c["map_location"][i].as_py(), scene_type=SceneType(c["scene_type"][i].as_py()),
            t0_us=int(c["t0_us"][i].as_py()),
            initial_state=f64("initial_state", STATE_SIZE).reshape(STATE_SIZE),
            pdm_closed_poses=f64("pdm_closed_poses", 3), centerline=f64("centerline", 3),
            route_lane_ids=tuple(strs("route_lane_ids").tolist()),
            map_polygons=polys("map_poly"), map_types=i64("map_types"), map_tokens=strs("map_tokens"),
            num_obs_steps=int(c["num_obs_steps"][i].as_py()),
            obj_step=i64("obj_step"), obj_track=i64("obj_track"), obj_box=f64("obj_box", 5),
            track_tokens=strs("track_tokens"),
            track_is_agent=c["track_is_agent"][i].values.to_numpy(zero_copy_only=False).astype(bool),
            track_velocity=f64("track_velocity", 2), track_type=strs("track_type"),
            red_step=i64("red_step"), red_lane_connector=strs("red_lane_connector"), red_polygons=polys("red_poly"),
            past_times_us=i64("past_times_us"), past_states=f64("past_states", STATE_SIZE),
            human_future=human, pdm_closed_collided=tuple(strs("pdm_closed_collided").tolist()),
            pdm_closed_unstable=bool(c["pdm_closed_unstable"][i].as_py()))

    def contexts(self) -> Iterator[ScoringContext]:
        for i in range(len(self)):
            yield self.context(i)


def count_scenes(cache_dir: str | Path) -> int:
    """Scenes in all committed shards of a cache (row counts of memory-mapped files; nothing is decoded)."""
    n = 0
    for path in sorted((Path(cache_dir) / SHARDS_DIR).glob(f"*{SCENES_SUFFIX}")):
        with pa.memory_map(str(path)) as src:
            reader = ipc.open_file(src)
            n += sum(reader.get_batch(i).num_rows for i in range(reader.num_record_batches))
    return n


def read_shard(path: str | Path) -> list[ScoringContext]:
    """All contexts of one shard file."""
    return list(Shard(Path(path)).contexts())


def write_cache_manifest(cache_dir: str | Path, version: str, config, *, pdm_closed_memory: str,
                         key: str | None = None, counts: dict | None = None, inputs: dict | None = None) -> Path:
    """The cache's manifest; `key` (dims `content_key`) names the inputs its shards were built from."""
    dims = {"benchmark": version, "format": FORMAT, "pdm_closed_memory": pdm_closed_memory}
    if key is not None:
        dims["content_key"] = key
    return write_manifest(cache_dir, STAGE, config, inputs=inputs, dims=dims, counts=counts)


def check_cache_manifest(manifest, cache_dir: Path, version: str, pdm_closed_memory: str | None) -> None:
    """Raise ManifestMismatchError unless a metric-cache manifest has this version, format and memory setting
    (None: any memory setting)."""
    have = manifest.dims.get("benchmark")
    if manifest.stage != STAGE or have != version:
        raise ManifestMismatchError(
            f"{cache_dir} holds a {manifest.stage!r} output for benchmark {have!r}",
            expected=f"a {version} metric cache (PDM-Closed and the observation horizon differ between versions)",
            fix=f"choose another --cache-dir for the {version} cache (a v1 and a v2 cache cannot share one), "
                f"or use --benchmark {have}")
    fmt = manifest.dims.get("format")
    if fmt != FORMAT:
        raise ManifestMismatchError(
            f"metric cache {cache_dir} has format {fmt!r}", expected=f"format {FORMAT!r} (this cddrive's)",
            fix="rebuild it in place with `cddrive cache-metrics --overwrite`, or choose another --cache-dir")
    memory = manifest.dims.get("pdm_closed_memory")
    if pdm_closed_memory is not None and memory != pdm_closed_memory:
        raise ManifestMismatchError(
            f"metric cache {cache_dir} was built with pdm_closed_memory = {memory!r}",
            expected=f"pdm_closed_memory = {pdm_closed_memory!r} (PDM-Closed, hence EP, differs between the two)",
            fix=f"choose another --cache-dir for the {pdm_closed_memory!r} cache, set pdm_closed_memory = {memory!r} "
                f"in the stage's config, or rebuild it in place with `cddrive cache-metrics --overwrite`")


class MetricCacheStore:
    """A metric-cache directory opened for one benchmark version (and, when given, PDM-Closed memory setting).

    Raises (on construction):
        MissingDataError: no manifest; ManifestMismatchError: another benchmark version, format or memory setting.
    """

    def __init__(self, cache_dir: str | Path, version: str, pdm_closed_memory: str | None = None):
        self.cache_dir = Path(cache_dir)
        self.version = version
        manifest = read_manifest(self.cache_dir, stage=STAGE)
        check_cache_manifest(manifest, self.cache_dir, version, pdm_closed_memory)
        self.manifest = manifest
        self._index: dict[str, tuple[Path, int]] | None = None
        self._shards: dict[Path, Shard] = {}

    def shard_paths(self) -> list[Path]:
        return sorted((self.cache_dir / SHARDS_DIR).glob(f"*{SCENES_SUFFIX}"))

    def shard(self, path: Path) -> Shard:
        if path not in self._shards:
            self._shards[path] = Shard(path)
        return self._shards[path]

    @property
    def index(self) -> dict[str, tuple[Path, int]]:
        if self._index is None:
            idx: dict[str, tuple[Path, int]] = {}
            for p in self.shard_paths():
                with pa.memory_map(str(p)) as src:
                    toks = ipc.open_file(src).read_all().column("token").to_pylist()
                for i, t in enumerate(toks):
                    idx[t] = (p, i)
            self._index = idx
        return self._index

    def tokens(self) -> list[str]:
        return list(self.index)

    def __contains__(self, token: str) -> bool:
        return token in self.index

    def load(self, token: str) -> ScoringContext:
        try:
            path, row = self.index[token]
        except KeyError:
            raise MissingDataError(f"scene {token} is not in the metric cache {self.cache_dir}",
                                   fix="build the cache for the split that holds it (`cddrive cache-metrics`)") \
                from None
        return self.shard(path).context(row)

    def iter_contexts(self) -> Iterator[ScoringContext]:
        for p in self.shard_paths():
            yield from Shard(p).contexts()
