"""Metric-cache builder: NAVSIM's answers on the fixture, observation quirks, PDM-Closed, bad input."""
from __future__ import annotations

import collections
import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from pipelines.pdm.cache import MetricCacheConfig, build_context
from pipelines.pdm.context import MapLayer, SceneType
from pipelines.pdm.observation import interpolate_observation, red_lights_per_step
from pipelines.pdm.route import RouteError
from pipelines.scenes.model import Annotations
from scenes import with_cut_in

LOG_NAME = "2021.09.07.00.00.00_veh-99_00001_00020"

# NAVSIM's PDM-Closed trajectory on the fixture (upstream metric cache, v2 = main @ 0a380a9; v1.1 gives the
# same poses here): poses at indices 0, 10, 25, 50 (global x, y, heading).
NAVSIM_PDM_CLOSED = {
    "3117be3416acbba3": [[664618.6025866405, 3997650.9844555436, 0.5235987756284923],
                         [664627.4376029659, 3997656.0853545973, 0.5235987756167461],
                         [664642.4673068383, 3997664.762758174, 0.5235987755960936],
                         [664669.8637068309, 3997680.5800770847, 0.5235987755814163]],
    "a6cf070c240e020b": [[664644.583348754, 3997665.9844555436, 0.5235987755702847],
                         [664653.4001223514, 3997671.0748221534, 0.5235987755702847],
                         [664668.2770395969, 3997679.6640143297, 0.523598775591188],
                         [664694.9812233814, 3997695.0816820264, 0.5235987755816032]],
}


@lru_cache(maxsize=2)
def _windows(root: str):
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import read_log
    log = read_log(Path(root) / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl")
    return {w.token: w for w in scene_windows(log, SceneFilter(frame_interval=1))}


@pytest.fixture(scope="module")
def nmap(fixture_root):
    from pipelines.scenes.maps import load_map
    return load_map(fixture_root / "maps", "us-nv-las-vegas-strip")


@pytest.fixture(scope="module")
def ctx_v2(fixture_root, nmap):
    w = _windows(str(fixture_root))
    return {t: build_context(w[t], nmap, MetricCacheConfig("v2")) for t in ("3117be3416acbba3", "a6cf070c240e020b")}


def test_fixture_context_matches_navsim(ctx_v2):
    ctx = ctx_v2["3117be3416acbba3"]
    assert ctx.route_lane_ids == ("2001", "2002", "4001", "4002", "2007", "2008")
    assert ctx.centerline.shape == (273, 3)
    assert np.sum(np.hypot(*np.diff(ctx.centerline[:, :2], axis=0).T)) == pytest.approx(270.0, abs=1e-6)
    counts = collections.Counter(MapLayer(t).name for t in ctx.map_types)
    assert counts == {"ROADBLOCK": 8, "LANE": 16, "LANE_CONNECTOR": 16, "INTERSECTION": 1, "CARPARK_AREA": 1}
    assert list(ctx.map_types[:8]) == [MapLayer.ROADBLOCK] * 8  # insertion order: roadblocks first
    assert ctx.num_obs_steps == 41 and len(ctx.red_step) == 0
    assert ctx.human_future.shape == (8, 3) and ctx.scene_type == SceneType.ORIGINAL
    np.testing.assert_allclose(ctx.human_future[:, 0], np.arange(1, 9) * 5.0, atol=1e-6)
    np.testing.assert_allclose(ctx.initial_state[:4], [664618.6026, 3997650.9845, 0.5236, 10.0], atol=1e-4)
    assert np.all(ctx.initial_state[7:] == 0)
    assert ctx.past_states.shape == (4, 11) and np.all(np.diff(ctx.past_times_us) > 0)


def test_red_light_from_index_15_off_route_absent(ctx_v2):
    ctx = ctx_v2["a6cf070c240e020b"]
    assert ctx.red_step.tolist() == list(range(15, 41))
    assert set(ctx.red_lane_connector.tolist()) == {"4001"}  # 4009 is red too but off-route


@pytest.mark.parametrize("token", sorted(NAVSIM_PDM_CLOSED))
def test_pdm_closed_matches_navsim(ctx_v2, token):
    poses = ctx_v2[token].pdm_closed_poses
    assert poses.shape == (51, 3)
    np.testing.assert_allclose(poses[[0, 10, 25, 50]], NAVSIM_PDM_CLOSED[token], rtol=0, atol=1e-6)


def test_v1_cache_has_longer_observation_and_no_red_lights(fixture_root, nmap):
    ctx = build_context(_windows(str(fixture_root))["a6cf070c240e020b"], nmap, MetricCacheConfig("v1"))
    assert ctx.version == "v1" and ctx.num_obs_steps == 51 and len(ctx.red_step) == 0
    np.testing.assert_allclose(ctx.pdm_closed_poses[50], NAVSIM_PDM_CLOSED["a6cf070c240e020b"][3], atol=1e-6)


def test_missing_route_is_a_typed_error_naming_the_token(fixture_root, nmap):
    w = _windows(str(fixture_root))["3117be3416acbba3"]
    frames = list(w.log.frames)
    c = w.current_index
    frames[c] = dataclasses.replace(frames[c], roadblock_ids=("424242",))
    bad = dataclasses.replace(w, log=dataclasses.replace(w.log, frames=tuple(frames)))
    with pytest.raises(RouteError, match="3117be3416acbba3"):
        build_context(bad, nmap, MetricCacheConfig("v2"))


# -- observation quirks, on hand-built frames ---------------------------------------------------------------
def _frame(template, t_index: int, boxes: list[tuple], lights=()):
    """A frame at the origin (ego pose 0) holding boxes (token, name, x, y, heading, vx, vy)."""
    ann = Annotations(
        boxes=np.array([[b[2], b[3], 0.0, 4.0, 2.0, 1.5, b[4]] for b in boxes]).reshape(-1, 7),
        names=np.array([b[1] for b in boxes]), velocity_3d=np.array([[b[5], b[6], 0.0] for b in boxes]).reshape(-1, 3),
        instance_tokens=np.array([f"{b[0]}{t_index}" for b in boxes]), track_tokens=np.array([b[0] for b in boxes]))
    return dataclasses.replace(template, annotations=ann, ego_translation=np.zeros(3),
                               ego_rotation=np.array([1.0, 0, 0, 0]), traffic_lights=tuple(lights),
                               timestamp_us=t_index * 500_000)


def test_observation_quirks(fixture_root):
    tmpl = _windows(str(fixture_root))["3117be3416acbba3"].current_frame
    frames = []
    for j in range(9):
        boxes = [("mover", "vehicle", 2.0 * j, 0.0, 3.1 if j < 4 else -3.1, 4.0, 0.0)]
        if j == 3:
            boxes.append(("single", "pedestrian", 10.0, 5.0, 0.3, 1.0, 1.0))
        if j in (1, 4):
            boxes.append(("gappy", "traffic_cone", 5.0, 5.0, 0.0, 9.0, 9.0))
        frames.append(_frame(tmpl, j, boxes))
    obs = interpolate_observation(frames, 4.0)
    tokens = obs.track_tokens[obs.obj_track]
    # single-frame track: in every one of the 41 steps, unchanged
    single = tokens == "single"
    assert single.sum() == 41 and np.all(obs.obj_box[single, 0] == 10.0)
    # gappy track: only between its first and last sighting (t = 0.5 .. 2.0 s), bridged
    gappy_steps = obs.obj_step[tokens == "gappy"]
    assert gappy_steps.min() == 5 and gappy_steps.max() == 20 and len(gappy_steps) == 16
    # static objects carry no velocity
    assert np.all(obs.track_velocity[list(obs.track_tokens).index("gappy")] == 0)
    # heading unwrapped across +-pi: the mover's heading stays near pi, never crosses 0
    mover = tokens == "mover"
    assert np.all(np.abs(np.abs(obs.obj_box[mover, 2]) - np.pi) < 0.05)
    # linear interpolation of the centre
    np.testing.assert_allclose(obs.obj_box[mover, 0], np.arange(41) * 0.4, atol=1e-9)
    # first-appearance velocity of the pedestrian
    assert obs.track_velocity[list(obs.track_tokens).index("single")].tolist() == [1.0, 1.0]


def test_red_lights_sample_and_hold(fixture_root):
    tmpl = _windows(str(fixture_root))["3117be3416acbba3"].current_frame
    frames = [_frame(tmpl, j, [], lights=[(7, j >= 2), (8, True)]) for j in range(9)]

    class Lane:
        polygon = "poly7"

    steps, ids, polys = red_lights_per_step(frames, {"7": Lane()}, 41)
    assert steps.tolist() == list(range(10, 41)) and set(ids.tolist()) == {"7"}


# -- PDM-Closed's memory across the scenes of a log (issue 6) -----------------------------------------------
CUT_IN = "cutin00000000000"
CUT_IN_AHEAD_M = 30.0  # the cut-in car, parked this far ahead of the second scene's t0 rear axle


def _scene_pair(fixture_root):
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import read_log
    log = with_cut_in(read_log(Path(fixture_root) / "navsim_logs" / "mini" / f"{LOG_NAME}.pkl"), 3, CUT_IN_AHEAD_M,
                      CUT_IN)
    return [w for w in scene_windows(log, SceneFilter(frame_interval=1)) if w.current_index in (3, 4)]


def _progress_m(ctx) -> float:
    """PDM-Closed's distance along the ego's t0 heading after 4 s."""
    d = ctx.pdm_closed_poses[40, :2] - ctx.initial_state[:2]
    return float(d @ [np.cos(ctx.initial_state[2]), np.sin(ctx.initial_state[2])])


def test_pdm_closed_remembers_a_cut_in_across_scenes(fixture_root, nmap):
    from pipelines.pdm.cache import build_log_contexts
    from pipelines.pdm.config import get_config
    from pipelines.pdm.scorer import score_trajectories

    pair = _scene_pair(fixture_root)
    navsim = [c for _, c in build_log_contexts(pair, nmap, MetricCacheConfig("v2", pdm_closed_memory="navsim"))]
    fresh = [c for _, c in build_log_contexts(pair, nmap, MetricCacheConfig("v2", pdm_closed_memory="per-scene"))]
    # scene A: the cut-in overlaps the ego at t0, so PDM-Closed marks it collided in both modes
    assert CUT_IN in navsim[0].pdm_closed_collided and CUT_IN in fresh[0].pdm_closed_collided
    np.testing.assert_array_equal(navsim[0].pdm_closed_poses, fresh[0].pdm_closed_poses)
    # scene B, per scene: a fresh planner sees the parked car 30 m ahead and stops behind it
    ego_front_m, car_rear_m = 4.049, CUT_IN_AHEAD_M - 2.4
    assert _progress_m(fresh[1]) + ego_front_m < car_rear_m - 1.0
    assert fresh[1].pdm_closed_collided == ()
    # scene B, NAVSIM's reused planner: the car is still in its collided set, so PDM-Closed drives on free road,
    # exactly as if the car were not there
    assert navsim[1].pdm_closed_collided == (CUT_IN,)
    free_log = dataclasses.replace(pair[1].log, frames=tuple(
        dataclasses.replace(f, annotations=Annotations(
            boxes=f.annotations.boxes[:-1], names=f.annotations.names[:-1],
            velocity_3d=f.annotations.velocity_3d[:-1], instance_tokens=f.annotations.instance_tokens[:-1],
            track_tokens=f.annotations.track_tokens[:-1])) if i >= 3 else f for i, f in enumerate(pair[1].log.frames)))
    free = build_context(dataclasses.replace(pair[1], log=free_log), nmap, MetricCacheConfig("v2"))
    np.testing.assert_array_equal(navsim[1].pdm_closed_poses, free.pdm_closed_poses)
    assert _progress_m(navsim[1]) > 35.0 > _progress_m(fresh[1])
    # EP of a candidate braking at 3 m/s^2 to a stop 16.7 m on (short of the car): per scene, PDM-Closed (stopped
    # behind the car, no collision) normalises it; NAVSIM's PDM-Closed drives into the parked car in the scored
    # log replay, so its progress is masked and the candidate normalises itself
    t = 0.5 * np.arange(1, 9)
    brake = np.stack([np.where(t < 10 / 3, 10 * t - 1.5 * t**2, 50 / 3), np.zeros(8), np.zeros(8)], axis=-1)[None]
    v2 = get_config("v2")
    ours = {m: score_trajectories(c[1], brake, 0.5, v2) for m, c in (("navsim", navsim), ("per-scene", fresh))}
    assert ours["navsim"].no_at_fault_collisions[0] == ours["per-scene"].no_at_fault_collisions[0] == 1.0
    assert ours["navsim"].ego_progress[0] == 1.0
    expected = ours["per-scene"].progress_m[0] / _progress_along_centerline(fresh[1], v2)
    assert expected < 1.0 and ours["per-scene"].ego_progress[0] == pytest.approx(expected, rel=1e-9)


def _progress_along_centerline(ctx, config) -> float:
    """Raw progress of the re-simulated PDM-Closed trajectory (its EP normaliser when it does not collide)."""
    from pipelines.pdm.scorer import score_states
    from pipelines.pdm.simulation import pdm_closed_samples, simulate
    states = simulate(ctx.initial_state, pdm_closed_samples(ctx.pdm_closed_poses, ctx.t0_us, config)[None], config)
    sub = score_states(ctx, states, config)
    assert sub.multiplicative_metrics_prod[0] == 1.0
    return float(sub.progress_m[0])


def test_a_failed_scene_leaves_the_memory_as_it_was(fixture_root, nmap):
    from pipelines.pdm.cache import build_log_contexts
    a, b = _scene_pair(fixture_root)
    frames = list(a.log.frames)
    frames[a.current_index] = dataclasses.replace(frames[a.current_index], roadblock_ids=("424242",))
    broken = dataclasses.replace(a, log=dataclasses.replace(a.log, frames=tuple(frames)))
    out = list(build_log_contexts([broken, b], nmap, MetricCacheConfig("v2")))
    assert isinstance(out[0][1], RouteError) and out[1][1].pdm_closed_collided == ()
