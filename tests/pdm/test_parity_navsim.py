"""Parity of our metric cache with NAVSIM's own MetricCacheProcessor (v2, main @ 0a380a9) on the fixture.

Needs `navsim` and `nuplan` importable (an environment with upstream NAVSIM installed); skipped otherwise.
Run with `-m navsim`. Compares, per scene: route lanes, centerline, drivable map (tokens, types), the 10 Hz
observation (tokens and boxes per step), red lights per step and the PDM-Closed poses.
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

    ref = NavsimReference(fixture_root / "maps")
    if ref.version != "v2":
        pytest.skip("the installed navsim is v1.1; this compares v2 metric caches")
    return ref


def _navsim_caches(navsim, fixture_root):
    from pipelines.scenes.logs import load_frame_dicts

    frames = load_frame_dicts(fixture_root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    out = {}
    for start in range(0, len(frames) - 14 + 1):
        mc = navsim.metric_cache(frames[start:start + 14])
        out[frames[start + 3]["token"]] = mc
    return out


def test_metric_cache_parity_v2(navsim, fixture_root):
    from pipelines.pdm.cache import MetricCacheConfig, build_context
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import read_log
    from pipelines.scenes.maps import load_map

    ref = _navsim_caches(navsim, fixture_root)
    log = read_log(fixture_root / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    nmap = load_map(navsim.maps_root, log.map_location)
    for w in scene_windows(log, SceneFilter(frame_interval=1)):
        mc = ref[w.token]
        ctx = build_context(w, nmap, MetricCacheConfig("v2"))
        assert list(ctx.route_lane_ids) == list(mc.route_lane_ids)
        np.testing.assert_allclose(ctx.centerline[:, :2], mc.centerline._states_se2_array[:, :2], atol=1e-9)
        assert list(ctx.map_tokens) == list(mc.drivable_area_map.tokens)
        assert [int(t) for t in ctx.map_types] == [int(t.value) for t in mc.drivable_area_map.map_types]
        poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading]
                          for s in mc.trajectory.get_sampled_trajectory()])
        np.testing.assert_allclose(ctx.pdm_closed_poses, poses, atol=1e-6)
        tokens = ctx.track_tokens[ctx.obj_track]
        for k, det in enumerate(mc.observation.detections_tracks):
            objs = det.tracked_objects.tracked_objects
            mine = ctx.obj_step == k
            assert list(tokens[mine]) == [o.track_token for o in objs]
            ref_boxes = np.array([[o.center.x, o.center.y, o.center.heading] for o in objs]).reshape(-1, 3)
            np.testing.assert_allclose(ctx.obj_box[mine, :3], ref_boxes, atol=1e-6)
            red = [t for t in mc.observation[k].tokens if t.startswith("red_light")]
            assert [f"red_light_{i}" for i in ctx.red_lane_connector[ctx.red_step == k]] == red
