"""Parity of our metric cache with NAVSIM's own MetricCacheProcessor on the fixture (v2 main @ 0a380a9, v1.1).

Needs `navsim` and `nuplan` importable (an environment with upstream NAVSIM installed); skipped otherwise.
Run with `-m navsim`. NAVSIM's caches are built as its caching runs: one processor per log visiting the log's
scenes in order. Compares, per scene: the initial ego state (float32 dynamics, exactly), route lanes,
centerline, drivable map (tokens, types), the 10 Hz observation (tokens and boxes per step), red lights per
step, PDM-Closed's poses and its collided set; and, on the fixture log with a car cutting in (it overlaps the
ego in one scene and is parked ahead in the next), PDM-Closed with NAVSIM's memory and without it.
"""
from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.navsim

LOG_NAME = "2021.09.07.00.00.00_veh-99_00001_00020"


@pytest.fixture(scope="module")
def navsim(fixture_root):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    from pipelines.pdm.navsim_reference import NavsimReference

    return NavsimReference(fixture_root / "maps")


def _pdm_poses(mc) -> np.ndarray:
    states = mc.trajectory.get_sampled_trajectory()
    return np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])


def _log_pair(navsim, log, windows, memory):
    """Ours (build_log_contexts) and NAVSIM's (one processor per log, or a fresh one per scene) for a log."""
    from pipelines.pdm.cache import MetricCacheConfig, build_log_contexts
    from pipelines.scenes.logs import frame_to_dict
    from pipelines.scenes.maps import load_map

    dicts = [frame_to_dict(f) for f in log.frames]
    theirs = navsim.log_metric_caches([dicts[w.start:w.start + w.num_frames] for w in windows],
                                      fresh_per_scene=memory == "per-scene")
    nmap = load_map(navsim.maps_root, log.map_location)
    ours = [c for _, c in build_log_contexts(windows, nmap, MetricCacheConfig(navsim.version,
                                                                                pdm_closed_memory=memory))]
    return ours, theirs


def test_metric_cache_parity(navsim, fixture_root):
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import read_log

    log = read_log(fixture_root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    windows = scene_windows(log, SceneFilter(frame_interval=1))
    ours, theirs = _log_pair(navsim, log, windows, "navsim")
    for ctx, (mc, collided) in zip(ours, theirs):
        es = mc.ego_state
        ref_state = [es.rear_axle.x, es.rear_axle.y, es.rear_axle.heading,
                     es.dynamic_car_state.rear_axle_velocity_2d.x, es.dynamic_car_state.rear_axle_velocity_2d.y,
                     es.dynamic_car_state.rear_axle_acceleration_2d.x, es.dynamic_car_state.rear_axle_acceleration_2d.y]
        assert ctx.initial_state[:7].tolist() == [float(v) for v in ref_state]  # float32 dynamics, to the bit
        assert set(ctx.pdm_closed_collided) == set(collided)
        assert list(ctx.route_lane_ids) == list(mc.route_lane_ids)
        np.testing.assert_allclose(ctx.centerline[:, :2], mc.centerline._states_se2_array[:, :2], atol=1e-9)
        assert list(ctx.map_tokens) == list(mc.drivable_area_map.tokens)
        assert [int(t) for t in ctx.map_types] == [int(t.value) for t in mc.drivable_area_map.map_types]
        np.testing.assert_allclose(ctx.pdm_closed_poses, _pdm_poses(mc), rtol=0, atol=1e-9)
        if navsim.version == "v1":
            continue
        tokens = ctx.track_tokens[ctx.obj_track]
        for k, det in enumerate(mc.observation.detections_tracks):
            objs = det.tracked_objects.tracked_objects
            mine = ctx.obj_step == k
            assert list(tokens[mine]) == [o.track_token for o in objs]
            ref_boxes = np.array([[o.center.x, o.center.y, o.center.heading] for o in objs]).reshape(-1, 3)
            np.testing.assert_allclose(ctx.obj_box[mine, :3], ref_boxes, atol=1e-9)
            red = [t for t in mc.observation[k].tokens if t.startswith("red_light")]
            assert [f"red_light_{i}" for i in ctx.red_lane_connector[ctx.red_step == k]] == red


@pytest.mark.parametrize("memory", ["navsim", "per-scene"])
def test_cut_in_pair_matches_navsim(navsim, fixture_root, memory):
    """NAVSIM's reused processor drives through the remembered car in the second scene; a fresh processor per
    scene (the "per-scene" setting) stops behind it. Ours matches each."""
    from test_cache import _scene_pair

    a, b = _scene_pair(fixture_root)
    ours, theirs = _log_pair(navsim, a.log, [a, b], memory)
    for ctx, (mc, collided) in zip(ours, theirs):
        assert set(ctx.pdm_closed_collided) == set(collided)
        np.testing.assert_allclose(ctx.pdm_closed_poses, _pdm_poses(mc), rtol=0, atol=1e-9)
