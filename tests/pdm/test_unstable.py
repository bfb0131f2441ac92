"""Knife-edge flags (`unstable`): set exactly where a sub-score hinges on a comparison rounding could flip."""
import dataclasses

import numpy as np
import pytest
import shapely

from pipelines.pdm.comfort import is_comfortable, two_frame_extended_comfort
from pipelines.pdm.config import V1_CONFIG, V2_CONFIG
from pipelines.pdm.metrics import (EgoAreas, build_observation, driving_direction_compliance, ego_coords,
                                   lane_keeping, map_index_of, rectangles_intersect, traffic_light_compliance)
from pipelines.pdm.pdm_closed import choice_unstable
from pipelines.pdm.scorer import SubScores, apply_human_filter, progress_unstable, score_bounds, score_states
from pipelines.pdm.unstable import UNSTABLE_BITS, Unstable, count_unstable, unstable_names
from scenes import SceneSpec, Track, make_context, transform_context
from test_metrics import moving_box, states_const

NC, TTC = int(Unstable.NO_AT_FAULT_COLLISIONS), int(Unstable.TIME_TO_COLLISION_WITHIN_BOUND)


def _rear_ended(y_follower: float, version: str = "v2"):
    """The ego straddles the lane line (y = 0.9: in two lanes) at 5 m/s; a car at 9 m/s closes in from behind
    on the line y = y_follower and touches the ego's rear bumper after ~1.1 s."""
    n = 51 if version == "v1" else 41
    car = Track("follower", moving_box(-9.0, 9.0, y=y_follower, n=n), velocity=(9.0, 0.0))
    return make_context(SceneSpec(version=version, tracks=[car]))


@pytest.mark.parametrize("config", [V1_CONFIG, V2_CONFIG], ids=["v1", "v2"])
def test_follower_exactly_on_the_heading_line_is_a_coin_flip(config):
    """NC: arccos(dot) of -1.0 (pi: behind, not at fault) or of -1.0000000000000002 (NaN: not behind, so the
    lateral rule applies and the ego, in two lanes, is at fault). TTC is 0 either way (in two lanes, the first
    projected contact is with the follower's centroid ahead of the rear axle): not flagged."""
    sub = score_states(_rear_ended(0.9, config.version), states_const(v=5.0, y=0.9), config)
    assert sub.no_at_fault_collisions[0] == 1.0 and sub.time_to_collision_within_bound[0] == 0.0
    assert unstable_names(sub.unstable[0]) == ["no_at_fault_collisions"]
    # 0.3 m off the line the angle is 176 degrees: behind on every CPU, nothing flagged
    off = score_states(_rear_ended(0.6, config.version), states_const(v=5.0, y=0.9), config)
    assert off.no_at_fault_collisions[0] == 1.0 and off.unstable[0] == 0


@pytest.mark.parametrize("config", [V1_CONFIG, V2_CONFIG], ids=["v1", "v2"])
def test_leader_exactly_on_the_heading_line_flags_ttc(config):
    """TTC: a slower car exactly ahead is "ahead" when arccos(dot) gives 0 and not when the dot rounds above 1
    (NaN); in its own lane the ego is then out of danger. NC (a front-bumper collision) is 0 either way."""
    n = 51 if config.version == "v1" else 41
    for y, flagged in ((0.0, True), (0.3, False)):
        car = Track("leader", moving_box(12.0, 2.0, y=y, n=n), velocity=(2.0, 0.0))
        sub = score_states(make_context(SceneSpec(version=config.version, tracks=[car])), states_const(v=5.0),
                           config)
        assert sub.time_to_collision_within_bound[0] == 0.0 and sub.no_at_fault_collisions[0] == 0.0
        assert unstable_names(sub.unstable[0]) == (["time_to_collision_within_bound"] if flagged else []), y


@pytest.mark.parametrize("angle", [0.3, 1.0, 2.5, -2.0])
def test_the_flag_survives_rigid_motions(angle):
    """Rotated, the dot product lands on either side of -1; the flag is set whichever side it lands."""
    ctx = transform_context(_rear_ended(0.9), angle, (664000.0, 3997000.0))
    states = states_const(v=5.0, y=0.9)
    c, s = np.cos(angle), np.sin(angle)
    x, y = states[..., 0].copy(), states[..., 1].copy()
    states[..., 0], states[..., 1] = c * x - s * y + 664000.0, s * x + c * y + 3997000.0
    states[..., 2] = angle
    sub = score_states(ctx, states, V2_CONFIG)
    assert sub.unstable[0] & NC


def test_rectangle_contact_knife_edges():
    box = np.array([[[2.0, 1.0], [0.0, 1.0], [0.0, -1.0], [2.0, -1.0]]])  # FL, RL, RR, FR
    for dx, hit, edge in ((0.0, True, True), (-1e-6, True, False), (1e-10, False, True), (1e-6, False, False)):
        other = box + np.array([2.0 + dx, 0.0])  # touching at x = 2 when dx = 0
        got = rectangles_intersect(box, other, 1e-9)
        assert (bool(got[0][0]), bool(got[1][0])) == (hit, edge), dx


def _areas(k: int, t: int, oncoming=False) -> EgoAreas:
    z = np.zeros((k, t), dtype=bool)
    return EgoAreas(z, z, np.full((k, t), oncoming), z)


def test_lane_keeping_at_exactly_the_deviation_limit():
    ctx = make_context(SceneSpec())
    states = np.concatenate([states_const(y=y) for y in (0.5, 0.5 + 1e-6, 0.4)])
    coords = ego_coords(states, V2_CONFIG)
    coords[..., 4, 1] = np.array([0.5, 0.5 + 1e-6, 0.4])[:, None]  # the centre exactly on those lines
    lk, edge = lane_keeping(coords, _areas(3, 41), map_index_of(ctx), V2_CONFIG, return_unstable=True)
    assert lk.tolist() == [1.0, 0.0, 1.0] and edge.tolist() == [True, False, False]


def test_driving_direction_at_exactly_two_metres():
    coords = np.zeros((2, 41, 5, 2))
    coords[:, :, 4, 0] = np.arange(41) * 0.25  # 0.25 m per step, exact in binary
    areas = _areas(2, 41)
    oncoming = np.zeros((2, 41), dtype=bool)
    oncoming[0, 1:9] = True  # 8 steps against traffic: 2.0 m in one second
    oncoming[1, 1:8] = True  # 1.75 m
    ddc, edge = driving_direction_compliance(coords, dataclasses.replace(areas, oncoming=oncoming), V2_CONFIG,
                                             return_unstable=True)
    assert ddc.tolist() == [0.5, 1.0] and edge.tolist() == [True, False]


def _accel_states(ax: float) -> np.ndarray:
    s = states_const(v=5.0)
    s[..., 5] = ax
    return s


@pytest.mark.parametrize("config", [V1_CONFIG, V2_CONFIG], ids=["v1", "v2"])
def test_comfort_at_exactly_a_bound(config):
    states = np.concatenate([_accel_states(a) for a in (2.40, 2.40 - 1e-3, 2.30)])
    ok, edge = is_comfortable(states, config, return_unstable=True)
    assert ok.tolist() == [False, True, True] and edge.tolist() == [True, False, False]


def test_extended_comfort_identical_frames_is_stable():
    cur = states_const(v=5.0, k=2)
    ec, edge = two_frame_extended_comfort(cur, cur[0], V2_CONFIG, return_unstable=True)
    assert ec.tolist() == [1.0, 1.0] and not edge.any()


def test_red_light_touching_the_ego_box():
    coords = ego_coords(states_const(v=0.0, k=2), V2_CONFIG)
    front = float(coords[0, 0, 0, 0])  # FL x: the front bumper
    red = [shapely.box(front, -1.75, front + 5.0, 1.75), shapely.box(front + 1e-6, -1.75, front + 5.0, 1.75)]
    for poly, expect_tlc, expect_edge in ((red[0], 0.0, True), (red[1], 1.0, False)):
        obs = build_observation(41, np.zeros(0), np.zeros(0), np.zeros((0, 5)), np.zeros(0, str), np.zeros(0, bool),
                                np.zeros((0, 2)), np.arange(41), np.array([poly] * 41, dtype=object), V2_CONFIG)
        tlc, edge = traffic_light_compliance(coords, obs, np.zeros(2, bool), V2_CONFIG, np.zeros(2, bool))
        assert tlc.tolist() == [expect_tlc] * 2 and edge.tolist() == [expect_edge] * 2


def test_progress_normaliser_at_the_threshold():
    p, m = np.array([5.0, 2.0, 5.0]), np.ones(3)
    flags = np.zeros(3, bool)
    # z exactly 5 m: below the threshold EP is 1, above it the ratio -- which differs for the 2 m candidate
    assert progress_unstable(p, m, flags, 5.0, 5.0, 5.0, V2_CONFIG).tolist() == [False, True, False]
    # a knife-edge multiplier of the normalising row moves z from 8 m to 0
    p2 = np.array([8.0, 6.0])
    flags2 = np.array([True, False])
    assert progress_unstable(p2, np.ones(2), flags2, 8.0, 6.0, 8.0, V2_CONFIG).tolist() == [False, True]


def _subscores(score, progress, unstable=None):
    k = len(score)
    one = np.ones(k)
    return SubScores("v2", one, one, one, one, one, np.asarray(progress, float), one, traffic_light_compliance=one,
                     lane_keeping=one, history_comfort=one, score=np.asarray(score, float),
                     unstable=np.zeros(k, np.int32) if unstable is None else np.asarray(unstable, np.int32))


def test_pdm_closed_near_tie_is_flagged_but_a_structural_tie_is_not():
    poses = np.zeros((3, 41, 3))
    poses[1, :, 1] = 1.0  # a different trajectory (the +1 m path)
    poses[2] = poses[0]  # the same trajectory as the best
    near = _subscores([0.9, 0.9 - 1e-13, 0.9], [20.0, 20.0 - 1e-12, 20.0])
    assert choice_unstable(near, poses, 0, V2_CONFIG)
    exact = _subscores([0.9, 0.9, 0.9], [20.0, 20.0, 20.0])  # equal sub-scores: bit-identical everywhere
    assert not choice_unstable(exact, poses, 0, V2_CONFIG)
    apart = _subscores([0.9, 0.5, 0.9], [20.0, 10.0, 20.0])
    assert not choice_unstable(apart, poses, 0, V2_CONFIG)
    # EP clipped at 1 for both (progress well above the normaliser): an exact tie, the same everywhere
    clipped = dataclasses.replace(_subscores([0.5, 0.5, 0.5], [23.6, 29.4, 23.6]),
                                  multiplicative_metrics_prod=np.full(3, 0.5))
    assert not choice_unstable(clipped, poses, 0, V2_CONFIG)
    # ... but an EP a hair below 1 from a progress a hair below the normaliser's is decided by rounding
    fragile = _subscores([0.9, 0.9, 0.9], [20.0, 20.0 * (1 - 1e-15), 20.0])
    assert choice_unstable(fragile, poses, 0, V2_CONFIG)
    flagged = _subscores([0.9, 0.5, 0.9], [20.0, 10.0, 20.0], unstable=[0, TTC, 0])  # TTC 1 could make it win
    lo, hi = score_bounds(dataclasses.replace(flagged, time_to_collision_within_bound=np.array([1.0, 0.0, 1.0])),
                          V2_CONFIG)
    assert hi[1] > lo[1] and choice_unstable(flagged, poses, 0, V2_CONFIG)


def test_human_filter_on_a_knife_edge_flags_the_candidates():
    agent = _subscores([0.5, 0.5], [10.0, 10.0])
    agent = dataclasses.replace(agent, no_at_fault_collisions=np.array([0.0, 1.0]))
    human = dataclasses.replace(_subscores([0.0], [10.0], unstable=[NC]), no_at_fault_collisions=np.zeros(1))
    out = apply_human_filter(agent, human)
    assert out.no_at_fault_collisions.tolist() == [1.0, 1.0]
    assert out.unstable.tolist() == [NC, 0]  # the filter may or may not lift the 0
    stable_human = dataclasses.replace(human, unstable=np.zeros(1, np.int32))
    assert apply_human_filter(dataclasses.replace(agent, unstable=np.array([NC, 0], np.int32)),
                              stable_human).unstable.tolist() == [0, 0]


def test_bit_names_and_counts():
    assert UNSTABLE_BITS["no_at_fault_collisions"] == 1 and UNSTABLE_BITS["two_frame_extended_comfort"] == 512
    assert unstable_names(NC | TTC) == ["no_at_fault_collisions", "time_to_collision_within_bound"]
    assert count_unstable(np.array([0, NC, NC | TTC])) == {"rows": 2, "no_at_fault_collisions": 2,
                                                          "time_to_collision_within_bound": 1}
