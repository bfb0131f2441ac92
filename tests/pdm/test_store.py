"""Metric-cache store: lossless round trip, shared polygon pool, atomic shards, version manifest."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import shapely

from pipelines.core.errors import ManifestMismatchError, MissingDataError
from pipelines.pdm.context import SceneType, ScoringContext
from pipelines.pdm import store


def make_context(token: str, version: str = "v2", seed: int = 0, human: bool = True) -> ScoringContext:
    rng = np.random.default_rng(seed)
    polys = np.array([shapely.box(0, 0, 10, 10), shapely.box(10, 0, 20, 10), shapely.box(0, 10, 5, 15)], dtype=object)
    m = 7
    return ScoringContext(
        version=version, token=token, log_name="log_a", map_location="us-nv-las-vegas-strip",
        scene_type=SceneType.ORIGINAL if human else SceneType.SYNTHETIC, t0_us=1_600_000_000_123_456,
        initial_state=rng.normal(size=11), pdm_closed_poses=rng.normal(size=(51, 3)),
        centerline=rng.normal(size=(20, 3)), route_lane_ids=("2001", "4001"),
        map_polygons=polys, map_types=np.array([17, 0, 11]), map_tokens=np.array(["1001", "2001", "4001"], dtype=object),
        num_obs_steps=41, obj_step=np.sort(rng.integers(0, 41, m)), obj_track=rng.integers(0, 3, m),
        obj_box=rng.normal(size=(m, 5)), track_tokens=np.array(["a", "b", "c"], dtype=object),
        track_is_agent=np.array([True, False, True]), track_velocity=rng.normal(size=(3, 2)),
        track_type=np.array(["vehicle", "traffic_cone", "pedestrian"], dtype=object),
        red_step=np.array([15, 16]), red_lane_connector=np.array(["4001", "4001"], dtype=object),
        red_polygons=np.array([polys[2], polys[2]], dtype=object),
        past_times_us=np.array([1, 2, 3, 4]) * 500_000, past_states=rng.normal(size=(4, 11)),
        human_future=rng.normal(size=(8, 3)) if human else None)


def assert_same(a: ScoringContext, b: ScoringContext) -> None:
    for f in dataclasses.fields(ScoringContext):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in ("map_polygons", "red_polygons"):
            assert len(x) == len(y) and all(shapely.equals_exact(p, q, 0) for p, q in zip(x, y)), f.name
        elif x is None or y is None:
            assert x is None and y is None, f.name
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f.name)
        else:
            assert x == y, f.name


def test_round_trip_is_lossless(tmp_path):
    ctxs = [make_context("t1", seed=1), make_context("t2", seed=2, human=False)]
    path = store.write_shard(tmp_path, "log_a", ctxs)
    back = store.read_shard(path)
    assert [c.token for c in back] == ["t1", "t2"]
    for a, b in zip(ctxs, back):
        assert_same(a, b)


def test_polygons_are_pooled_per_shard(tmp_path):
    store.write_shard(tmp_path, "log_a", [make_context(f"t{i}", seed=i) for i in range(5)])
    pools = list((tmp_path / "shards").glob("log_a.*.polys.arrow"))
    assert len(pools) == 1
    shard = store.Shard(store.shard_path(tmp_path, "log_a"))
    assert len(shard.pool) == 3  # 5 scenes x (3 map + 2 red) polygons -> 3 distinct


def test_rewrite_replaces_pool_and_done_flag(tmp_path):
    assert not store.shard_done(tmp_path, "log_a")
    store.write_shard(tmp_path, "log_a", [make_context("t1")])
    assert store.shard_done(tmp_path, "log_a")
    ctx = dataclasses.replace(make_context("t1"), map_polygons=np.array([shapely.box(0, 0, 1, 1)] * 3, dtype=object))
    store.write_shard(tmp_path, "log_a", [ctx])
    assert len(list((tmp_path / "shards").glob("log_a.*.polys.arrow"))) == 1
    assert shapely.area(store.read_shard(store.shard_path(tmp_path, "log_a"))[0].map_polygons[0]) == 1.0


def test_truncated_shard_is_not_done(tmp_path):
    path = store.write_shard(tmp_path, "log_a", [make_context("t1")])
    path.write_bytes(path.read_bytes()[:100])
    assert not store.shard_done(tmp_path, "log_a")


def test_store_checks_the_benchmark_version(tmp_path):
    store.write_shard(tmp_path, "log_a", [make_context("t1", version="v1")])
    store.write_cache_manifest(tmp_path, "v1", None, pdm_closed_memory="navsim")
    with pytest.raises(ManifestMismatchError, match="v1"):
        store.MetricCacheStore(tmp_path, "v2")
    s = store.MetricCacheStore(tmp_path, "v1")
    assert s.tokens() == ["t1"] and s.load("t1").version == "v1"
    with pytest.raises(MissingDataError, match="nope"):
        s.load("nope")


def test_store_checks_pdm_closed_memory_and_format(tmp_path):
    ctx = dataclasses.replace(make_context("t1"), pdm_closed_collided=("trk_a", "red_light_7"),
                              pdm_closed_unstable=True)
    store.write_shard(tmp_path, "log_a", [ctx])
    store.write_cache_manifest(tmp_path, "v2", None, pdm_closed_memory="per-scene")
    back = store.MetricCacheStore(tmp_path, "v2", "per-scene").load("t1")
    assert back.pdm_closed_collided == ("trk_a", "red_light_7") and back.pdm_closed_unstable is True
    with pytest.raises(ManifestMismatchError, match="pdm_closed_memory = 'per-scene'") as err:
        store.MetricCacheStore(tmp_path, "v2", "navsim")
    assert "another --cache-dir" in str(err.value)
    store.MetricCacheStore(tmp_path, "v2")  # no memory setting asked for: any is accepted
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    manifest["dims"]["format"] = "cddrive-metric-cache/1"  # a cache of the float64-dynamics format
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ManifestMismatchError, match="format"):
        store.MetricCacheStore(tmp_path, "v2")


def test_store_without_manifest(tmp_path):
    with pytest.raises(MissingDataError):
        store.MetricCacheStore(tmp_path, "v2")
