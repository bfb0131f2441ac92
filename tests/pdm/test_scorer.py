"""score_trajectories: EP normalisation, human filter, aggregation, properties, bad input."""
import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipelines.core.errors import InvalidTrajectoryError, ManifestMismatchError
from pipelines.pdm.config import V1_CONFIG, V2_CONFIG
from pipelines.pdm.context import SceneType
from pipelines.pdm.scorer import aggregate, score_human, score_trajectories
from scenes import SceneSpec, Track, make_context, straight_poses, transform_context

CONFIGS = [pytest.param(V1_CONFIG, id="v1"), pytest.param(V2_CONFIG, id="v2")]
DISCRETE = ["no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
            "time_to_collision_within_bound", "traffic_light_compliance", "lane_keeping", "history_comfort",
            "comfort"]


def fan(k=6, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(1, 9) * 0.5
    v = rng.uniform(1, 10, k)
    lat = rng.uniform(-4, 4, k)
    return np.stack([v[:, None] * t, lat[:, None] * (t / 4) ** 2, np.arctan(lat[:, None] * t / 8 / v[:, None])], -1)


def scene(version, **kw):
    tracks = [Track("lead", np.array([40.0, 0.0, 0.0, 4.5, 2.0]), velocity=(0.0, 0.0)),
              Track("cone", np.array([25.0, -1.2, 0.0, 0.5, 0.5]), is_agent=False)]
    return make_context(SceneSpec(version=version, tracks=tracks, **kw))


@pytest.mark.parametrize("config", CONFIGS)
def test_ep_threshold_5m(config):
    # PDM-Closed makes 4 m < 5 m: EP is 1 for every compliant candidate
    ctx = make_context(SceneSpec(version=config.version, speed_mps=1.0, pdm_speed_mps=1.0))
    cand = np.stack([straight_poses(1.0, 8, 0.5), straight_poses(0.5, 8, 0.5)])
    sub = score_trajectories(ctx, cand, 0.5, config)
    assert sub.ego_progress.tolist() == [1.0, 1.0]
    # PDM-Closed makes 8 m > 5 m: EP = own progress / max(own, PDM-Closed)
    ctx = make_context(SceneSpec(version=config.version, speed_mps=2.0, pdm_speed_mps=2.0))
    cand = np.stack([straight_poses(2.0, 8, 0.5), straight_poses(1.0, 8, 0.5), straight_poses(3.0, 8, 0.5)])
    sub = score_trajectories(ctx, cand, 0.5, config)
    pdm_m = sub.progress_m[0]
    np.testing.assert_allclose(sub.ego_progress, [1.0, sub.progress_m[1] / pdm_m, 1.0], atol=1e-3)
    assert 0.4 < sub.ego_progress[1] < 0.7


def test_ep_v1_masked_and_v2_unmasked():
    # a candidate ploughing through a cone (NC 0.5) with more progress than PDM-Closed (Z = PDM-Closed)
    eps = {}
    for config in (V1_CONFIG, V2_CONFIG):
        cone = Track("cone", np.array([30.0, 0.0, 0.0, 0.5, 0.5]), is_agent=False)
        ctx = make_context(SceneSpec(version=config.version, speed_mps=8.0, pdm_speed_mps=4.0, tracks=[cone]))
        sub = score_trajectories(ctx, straight_poses(8.0, 8, 0.5)[None], 0.5, config)
        assert sub.no_at_fault_collisions[0] == 0.5
        eps[config.version] = sub.ego_progress[0]
    assert eps["v2"] == 1.0  # raw / Z clipped to 1 (unmasked numerator)
    assert 0.5 < eps["v1"] < 1.0  # 0.5 * raw / Z (masked; unmasked would be > 1.5)


@pytest.mark.parametrize("config", CONFIGS)
def test_identical_to_pdm_closed_has_ep_one(config):
    ctx = scene(config.version, pdm_speed_mps=7.0, speed_mps=7.0)
    local = ctx.pdm_closed_poses[1:41]  # ego at the origin: global == local
    sub = score_trajectories(ctx, local[None], 0.1, config)
    assert sub.ego_progress[0] == 1.0


@pytest.mark.parametrize("config", CONFIGS)
def test_permutation_and_batch_equal_singles(config):
    ctx = scene(config.version)
    cand = fan(6)
    full = score_trajectories(ctx, cand, 0.5, config)
    perm = np.random.default_rng(3).permutation(6)
    permuted = score_trajectories(ctx, cand[perm], 0.5, config)
    for name, col in full.as_dict().items():
        np.testing.assert_allclose(getattr(permuted, name), col[perm], atol=1e-9, err_msg=name)
        singles = np.concatenate([getattr(score_trajectories(ctx, cand[i:i + 1], 0.5, config), name)
                                  for i in range(6)])
        np.testing.assert_allclose(singles, col, atol=1e-9, err_msg=name)


@settings(max_examples=8, deadline=None)
@given(angle=st.floats(-np.pi, np.pi), tx=st.floats(-5e3, 5e3), ty=st.floats(-5e3, 5e3),
       version=st.sampled_from(["v1", "v2"]))
def test_rigid_motion_invariance(angle, tx, ty, version):
    config = V1_CONFIG if version == "v1" else V2_CONFIG
    ctx = scene(version, intersection=(50.0, 60.0))
    cand = fan(5, seed=1)
    a = score_trajectories(ctx, cand, 0.5, config)
    b = score_trajectories(transform_context(ctx, angle, (tx, ty)), cand, 0.5, config)
    for name in DISCRETE:
        if getattr(a, name) is not None:
            assert getattr(a, name).tolist() == getattr(b, name).tolist(), name
    np.testing.assert_allclose(a.ego_progress, b.ego_progress, atol=1e-6)
    np.testing.assert_allclose(a.score, b.score, atol=1e-6)


def test_v1_pdms_formula():
    ctx = scene("v1")
    sub = score_trajectories(ctx, fan(4), 0.5, V1_CONFIG)
    expect = (sub.no_at_fault_collisions * sub.drivable_area_compliance
              * (5 * sub.time_to_collision_within_bound + 5 * sub.ego_progress + 2 * sub.comfort) / 12)
    np.testing.assert_allclose(sub.score, expect, atol=1e-12)
    assert sub.traffic_light_compliance is None and sub.lane_keeping is None


def test_v2_denominator_14_without_ec_and_16_with():
    ctx = scene("v2")
    cand = fan(3)
    sub = score_trajectories(ctx, cand, 0.5, V2_CONFIG)
    w = 5 * sub.ego_progress + 5 * sub.time_to_collision_within_bound + 2 * sub.lane_keeping + 2 * sub.history_comfort
    np.testing.assert_allclose(sub.score, sub.multiplicative_metrics_prod * w / 14, atol=1e-12)
    ec = dataclasses.replace(sub, two_frame_extended_comfort=np.array([1.0, 0.0, np.nan]))
    out = aggregate(ec, V2_CONFIG).score
    np.testing.assert_allclose(out, sub.multiplicative_metrics_prod * (w + [2, 0, 0]) / [16, 16, 14], atol=1e-12)


def test_human_filter_lifts_metric_the_human_also_fails():
    # the human drives through a red light: TLC of the agent is lifted to 1 on original scenes only
    for scene_type, tlc in [(SceneType.ORIGINAL, 1.0), (SceneType.SYNTHETIC, 0.0)]:
        ctx = make_context(SceneSpec(version="v2", red_light=(15.0, 17.0), scene_type=scene_type))
        sub = score_trajectories(ctx, straight_poses(5.0, 8, 0.5)[None], 0.5, V2_CONFIG)
        assert sub.traffic_light_compliance[0] == tlc
        assert sub.multiplicative_metrics_prod[0] == tlc
    human = score_human(make_context(SceneSpec(version="v2", red_light=(15.0, 17.0))), V2_CONFIG)
    assert human.traffic_light_compliance[0] == 0.0 and human.ego_progress[0] == 1.0


def test_bad_input_errors():
    ctx = scene("v2")
    bad = fan(2)
    bad[1, 3, 0] = np.nan
    with pytest.raises(InvalidTrajectoryError, match=ctx.token):
        score_trajectories(ctx, bad, 0.5, V2_CONFIG)
    with pytest.raises(InvalidTrajectoryError, match="8 poses"):
        score_trajectories(ctx, fan(2), 0.5, V2_CONFIG, num_poses=10)
    with pytest.raises(ManifestMismatchError, match="v2"):
        score_trajectories(ctx, fan(2), 0.5, V1_CONFIG)
