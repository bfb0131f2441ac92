"""Named micro-scenarios for each sub-metric, on hand-built straight-road scenes (tests/pdm/scenes.py)."""
import numpy as np
import pytest

from pipelines.pdm.config import V1_CONFIG, V2_CONFIG
from pipelines.pdm.scorer import score_states
from scenes import SceneSpec, Track, make_context


def states_const(v=5.0, y=0.0, x0=0.0, heading=0.0, accel=0.0, k=1):
    """(k, 41, 11) straight states along `heading` with constant acceleration (speed clipped at 0)."""
    t = np.arange(41) * 0.1
    speed = np.maximum(v + accel * t, 0.0)
    dist = np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    s = np.zeros((k, 41, 11))
    s[:, :, 0] = x0 + dist * np.cos(heading)
    s[:, :, 1] = y + dist * np.sin(heading)
    s[:, :, 2] = heading
    s[:, :, 3] = speed
    s[:, :, 5] = np.where(speed > 0, accel, 0.0)
    return s


def moving_box(x0, v, y=0.0, heading=0.0, n=41, length=4.5, width=2.0):
    t = np.arange(n) * 0.1
    return np.stack([x0 + v * t, np.full(n, y), np.full(n, heading), np.full(n, length), np.full(n, width)], -1)


CONFIGS = [pytest.param(V1_CONFIG, id="v1"), pytest.param(V2_CONFIG, id="v2")]


@pytest.mark.parametrize("config", CONFIGS)
def test_rear_ended_while_stopped_is_not_at_fault(config):
    n = 51 if config.version == "v1" else 41
    car = Track("rear", moving_box(-12.0, 6.0, n=n), velocity=(6.0, 0.0))
    ctx = make_context(SceneSpec(version=config.version, speed_mps=0.0, tracks=[car]))
    sub = score_states(ctx, states_const(v=0.0), config)
    assert sub.no_at_fault_collisions[0] == 1.0


@pytest.mark.parametrize("config", CONFIGS)
def test_head_on_collision_is_zero(config):
    n = 51 if config.version == "v1" else 41
    car = Track("oncoming", moving_box(40.0, -5.0, heading=np.pi, n=n), velocity=(-5.0, 0.0))
    ctx = make_context(SceneSpec(version=config.version, tracks=[car]))
    sub = score_states(ctx, states_const(v=5.0), config)
    assert sub.no_at_fault_collisions[0] == 0.0


@pytest.mark.parametrize("config", CONFIGS)
def test_static_cone_is_half(config):
    cone = Track("cone", np.array([15.0, 0.0, 0.0, 0.5, 0.5]), is_agent=False, type_name="traffic_cone")
    ctx = make_context(SceneSpec(version=config.version, tracks=[cone]))
    sub = score_states(ctx, np.concatenate([states_const(v=5.0), states_const(v=5.0, y=3.5)]), config)
    assert sub.no_at_fault_collisions.tolist() == [0.5, 1.0]


def test_lateral_collision_depends_on_multiple_lanes():
    # a car alongside the ego, drifting into its lane from the left: lateral contact, at fault only when
    # the ego straddles two lanes
    t = np.arange(41) * 0.1
    box = moving_box(1.461, 5.0, n=41)
    box[:, 1] = np.maximum(2.0, 3.5 - 1.0 * t)
    car = Track("side", box, velocity=(5.0, -1.0))
    ctx = make_context(SceneSpec(version="v2", tracks=[car]))
    own_lane = states_const(v=5.0, y=0.0)
    straddle = states_const(v=5.0, y=0.9)  # left corners over the lane line
    sub = score_states(ctx, np.concatenate([own_lane, straddle]), V2_CONFIG)
    assert sub.no_at_fault_collisions.tolist() == [1.0, 0.0]


def test_initial_overlap_removed_in_v2_only():
    car = Track("overlap", np.array([3.0, 0.0, 0.0, 4.5, 2.0]), velocity=(0.0, 0.0))
    for config, nc in [(V1_CONFIG, 0.0), (V2_CONFIG, 1.0)]:
        ctx = make_context(SceneSpec(version=config.version, tracks=[car]))
        assert score_states(ctx, states_const(v=1.0), config).no_at_fault_collisions[0] == nc


@pytest.mark.parametrize("config", CONFIGS)
def test_one_corner_off_drivable_area(config):
    ctx = make_context(SceneSpec(version=config.version, drivable_y=(-1.75, 1.75)))
    # heading 0.2 rad near the right edge: only the rear-right corner leaves the road
    s = states_const(v=0.0, y=-0.55, heading=0.05)
    sub = score_states(ctx, np.concatenate([states_const(v=5.0), s]), config)
    from pipelines.pdm.metrics import ego_coords
    c = ego_coords(s[0, :1], config)[0, :4]
    assert (c[:, 1] < -1.75).sum() == 1  # exactly one corner off
    assert sub.drivable_area_compliance.tolist() == [1.0, 0.0]


@pytest.mark.parametrize("config", CONFIGS)
def test_wrong_way_driving(config):
    ctx = make_context(SceneSpec(version=config.version))
    s = np.concatenate([states_const(v=1.5, y=3.5), states_const(v=5.0, y=3.5), states_const(v=8.0, y=3.5)])
    # 10 steps of 0.15 / 0.5 / 0.8 m inside the 1 s window: 1.5 m, 5 m, 8 m
    assert score_states(ctx, s, config).driving_direction_compliance.tolist() == [1.0, 0.5, 0.0]


def test_wrong_way_in_intersection_exempt_in_v2_only():
    s = states_const(v=8.0, y=3.5)
    for config, ddc in [(V1_CONFIG, 0.0), (V2_CONFIG, 1.0)]:
        ctx = make_context(SceneSpec(version=config.version, intersection=(-20.0, 60.0)))
        assert score_states(ctx, s, config).driving_direction_compliance[0] == ddc


def test_red_light_crossed():
    ctx = make_context(SceneSpec(version="v2", red_light=(20.0, 22.0)))
    s = np.concatenate([states_const(v=6.0), states_const(v=6.0, accel=-3.0)])  # second stops at ~6 m
    assert score_states(ctx, s, V2_CONFIG).traffic_light_compliance.tolist() == [0.0, 1.0]


@pytest.mark.parametrize("config", CONFIGS)
def test_lead_car_closing_inside_ttc_horizon(config):
    n = 51 if config.version == "v1" else 41
    lead = Track("lead", np.array([27.25, 0.0, 0.0, 4.5, 2.0]), velocity=(0.0, 0.0))
    ctx = make_context(SceneSpec(version=config.version, tracks=[lead]))
    # decelerates from 10 m/s to a stop 0.95 m behind the lead car: no collision, but the 0.9 s
    # projection at ~3 s overlaps it
    braking = states_const(v=10.0, accel=-2.5)
    sub = score_states(ctx, np.concatenate([braking, states_const(v=2.0)]), config)
    assert sub.no_at_fault_collisions.tolist() == [1.0, 1.0]
    assert sub.time_to_collision_within_bound.tolist() == [0.0, 1.0]
    assert n  # silence


def test_lane_keeping_two_seconds():
    ctx = make_context(SceneSpec(version="v2"))
    off = states_const(v=5.0, y=0.6)  # 0.6 m off the centerline for 4 s
    short = states_const(v=5.0)
    short[:, 10:25, 1] = 0.6  # 15 steps = 1.5 s off
    sub = score_states(ctx, np.concatenate([off, short, states_const(v=5.0, y=0.4)]), V2_CONFIG)
    assert sub.lane_keeping.tolist() == [0.0, 1.0, 1.0]


def test_lane_keeping_intersection_is_transparent():
    s = states_const(v=5.0, y=0.6)
    ctx = make_context(SceneSpec(version="v2", intersection=(5.0, 25.0)))  # interrupts the run
    assert score_states(ctx, s, V2_CONFIG).lane_keeping[0] == 1.0


def test_progress_raw_is_centre_arc_length():
    ctx = make_context(SceneSpec(version="v2"))
    sub = score_states(ctx, np.concatenate([states_const(v=5.0), states_const(v=5.0, heading=np.pi)]), V2_CONFIG)
    np.testing.assert_allclose(sub.progress_m, [20.0, 0.0], atol=1e-9)
