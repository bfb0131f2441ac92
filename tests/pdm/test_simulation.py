"""Simulation: sampling, LQR tracker, kinematic bicycle."""
import numpy as np
import pytest

from pipelines.core.errors import ConfigError
from pipelines.pdm.config import V1_CONFIG, V2_CONFIG, get_config
from pipelines.pdm.context import StateIndex
from pipelines.pdm.simulation import (
    bicycle_propagate,
    interpolate_trajectory,
    local_poses_to_samples,
    lqr_track,
    reference_profiles,
    sample_times_us,
    simulate,
)

T0 = 1_600_000_000_000_000


def _state(v=5.0):
    s = np.zeros(11)
    s[3] = v
    return s


def test_get_config_versions():
    assert get_config("v1") is V1_CONFIG and get_config("v2") is V2_CONFIG
    with pytest.raises(ConfigError, match="v1, v2"):
        get_config("v3")


def test_sampling_holds_last_pose_and_interpolates():
    local = np.array([[[5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]])  # 2 poses at 1 s spacing (2 s horizon)
    out = local_poses_to_samples(_state(), T0, local, 1.0)
    assert out.shape == (1, 41, 3)
    np.testing.assert_allclose(out[0, 5, 0], 2.5, atol=1e-4)  # 0.5 s -> halfway to the first pose
    np.testing.assert_allclose(out[0, 20:, 0], 10.0, atol=1e-9)  # held after 2 s


def test_heading_interpolation_unwraps():
    init = np.zeros(11)
    init[2] = np.pi - 0.1
    poses = np.array([[0.0, 0.0, -np.pi + 0.1]])  # +0.2 rad across the branch cut
    out = interpolate_trajectory(init, 0, poses, np.array([1_000_000]), np.array([500_000]))
    assert abs(abs(out[0, 2]) - np.pi) < 1e-9


def test_sample_times_are_41_at_100ms():
    st = sample_times_us(T0)
    assert len(st) == 41 and abs(int(st[-1] - st[0]) - 4_000_000) <= 2


def _reference_impl(poses, dt=0.1, jp=1e-4, cp=1e-2):
    """Direct restatement of the spec's least-squares fits with explicit design matrices and pinv."""
    d = np.diff(poses, axis=1)
    m = d.shape[1]
    b = poses.shape[0]
    y = d[..., :2].reshape(b, -1)
    h = poses[:, :-1, 2]
    col = np.zeros(y.shape)
    col[:, 0::2] = np.cos(h)
    col[:, 1::2] = np.sin(h)
    a = np.repeat(col[..., None] * dt**2, m, axis=2)
    a[..., 0] = col * dt
    a[:, np.repeat(np.triu(np.ones((m, m), bool), 1), 2, axis=0)] = 0
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)  # assignment, not subtraction: the upstream quirk (checked vs NAVSIM)
    r = np.concatenate([np.zeros((m - 2, 1)), band], 1)
    at = a.transpose(0, 2, 1)
    x = np.einsum("bij,bj->bi", np.linalg.pinv(at @ a + jp * r.T @ r) @ at, y)
    v = x[:, :1] + np.pad(np.cumsum(x[:, 1:] * dt, -1), [(0, 0), (1, 0)])
    th = np.arctan2(np.sin(d[..., 2]), np.cos(d[..., 2]))
    ak = np.repeat(np.tri(m)[None], b, 0)
    ak[:, :, 0] = v * dt
    ak[:, 1:, 1:] *= (v * dt**2)[:, None, 1:].transpose(0, 2, 1)
    q = cp * np.eye(m)
    q[0, 0] = 1e-10
    akt = ak.transpose(0, 2, 1)
    xk = np.einsum("bij,bj->bi", np.linalg.pinv(akt @ ak + q) @ akt, th)
    return v, xk[:, :1] + np.pad(np.cumsum(xk[:, 1:] * dt, -1), [(0, 0), (1, 0)])


def test_reference_profiles_match_explicit_least_squares():
    rng = np.random.default_rng(0)
    t = np.arange(41) * 0.1
    poses = []
    for i in range(5):
        v0, acc, kap = rng.uniform(0, 15), rng.uniform(-2, 2), rng.uniform(-0.05, 0.05)
        s = np.maximum(v0 * t + 0.5 * acc * t**2, 0) if i else np.zeros(41)
        h = 0.3 + kap * s
        x = np.cumsum(np.r_[0, np.diff(s) * np.cos(h[:-1])])
        y = np.cumsum(np.r_[0, np.diff(s) * np.sin(h[:-1])])
        poses.append(np.stack([x + 100, y - 50, h], -1))
    poses = np.array(poses)
    v, k = reference_profiles(poses, V2_CONFIG)
    v_ref, k_ref = _reference_impl(poses)
    np.testing.assert_allclose(v, v_ref, atol=1e-9)
    np.testing.assert_allclose(k, k_ref, atol=1e-9)


def test_straight_constant_speed_is_tracked():
    v = 8.0
    ref = np.zeros((1, 41, 3))
    ref[0, :, 0] = v * np.arange(41) * 0.1
    out = simulate(_state(v), ref, V2_CONFIG)
    np.testing.assert_allclose(out[0, :, 0], ref[0, :, 0], atol=1e-6)
    np.testing.assert_allclose(out[0, :, 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(out[0, :, 3], v, atol=1e-6)
    assert (out[0, 1:, 4] == 0).all() and (out[0, 1:, 6] == 0).all()  # vy = ay = 0 after t0


def test_longitudinal_gain_is_ten_elevenths():
    ref = np.zeros((1, 41, 3))
    ref[0, :, 0] = 10.0 * np.arange(41) * 0.1  # reference at 10 m/s
    vel, curv = reference_profiles(ref, V2_CONFIG)
    accel, _ = lqr_track(0, _state(4.0)[None], ref, vel, curv, V2_CONFIG)
    np.testing.assert_allclose(accel, 10.0 / 11.0 * (vel[0, 10] - 4.0), rtol=1e-12)


def test_stopping_controller():
    ref = np.zeros((1, 41, 3))
    vel, curv = reference_profiles(ref, V2_CONFIG)
    accel, rate = lqr_track(0, _state(0.1)[None], ref, vel, curv, V2_CONFIG)
    np.testing.assert_allclose(accel, -0.5 * (0.1 - vel[0, 10]), atol=1e-12)
    assert rate[0] == 0.0


def test_bicycle_lag_factors():
    s = _state(5.0)[None]
    nxt = bicycle_propagate(s, np.array([3.0]), np.array([0.3]), V2_CONFIG)
    np.testing.assert_allclose(nxt[0, 5], 1.0, rtol=1e-9)  # accel lag factor 1/3
    np.testing.assert_allclose(nxt[0, 7], 0.1 * 0.3 * 2.0 / 3.0, rtol=1e-9)  # steering lag 2/3
    np.testing.assert_allclose(nxt[0, 0], 0.5, rtol=1e-9)  # old speed integrates position


def test_batch_equals_singles():
    rng = np.random.default_rng(1)
    local = np.cumsum(rng.uniform(0, 3, (4, 8, 3)) * [1, 0.2, 0.02], axis=1)
    refs = local_poses_to_samples(_state(), T0, local, 0.5)
    batch = simulate(_state(), refs, V1_CONFIG)
    for i in range(4):
        np.testing.assert_allclose(batch[i], simulate(_state(), refs[i:i + 1], V1_CONFIG)[0], atol=1e-12)


def _explicit_lateral_command(state, ref_pose, v_ref, kappa, config):
    """The steering-rate LQR command from an explicit rollout of the 3x3 linearised error dynamics (spec 1.7)."""
    lqr = config.lqr
    dt, n = lqr.discretization_time_s, lqr.tracking_horizon_steps
    wb = config.vehicle.wheel_base_m
    v, delta = state[StateIndex.VELOCITY_X], state[StateIndex.STEERING_ANGLE]
    b_lon = n * dt
    accel = -b_lon * lqr.q_longitudinal * (v - v_ref) / (b_lon * lqr.q_longitudinal * b_lon + lqr.r_longitudinal)
    dx, dy = state[0] - ref_pose[0], state[1] - ref_pose[1]
    e = np.array([-dx * np.sin(ref_pose[2]) + dy * np.cos(ref_pose[2]),
                  np.arctan2(np.sin(state[2] - ref_pose[2]), np.cos(state[2] - ref_pose[2])), delta])
    b = np.zeros(3)
    for k in range(n):
        vk = v + k * dt * accel
        a_mat = np.array([[1.0, vk * dt, 0.0], [0.0, 1.0, vk * dt / wb], [0.0, 0.0, 1.0]])
        e = a_mat @ e + np.array([0.0, -vk * kappa[k] * dt, 0.0])
        b = a_mat @ b + np.array([0.0, 0.0, dt])
    e[1:] = np.arctan2(np.sin(e[1:]), np.cos(e[1:]))
    q = np.diag(lqr.q_lateral)
    return -(b @ q @ e) / (b @ q @ b + lqr.r_lateral)


@pytest.mark.parametrize("step", [0, 12, 29, 30, 35, 39])
def test_closed_form_lateral_lqr_matches_explicit_rollout(step):
    rng = np.random.default_rng(step)
    k = 6
    ref = np.zeros((k, 41, 3))
    ref[:, :, 0] = rng.uniform(2, 12, (k, 1)) * np.arange(41) * 0.1 + 300.0
    ref[:, :, 1] = rng.normal(0, 0.5, (k, 41)).cumsum(axis=1) * 0.1 - 40.0
    ref[:, :, 2] = rng.normal(0, 0.05, (k, 41)).cumsum(axis=1)
    vel, curv = reference_profiles(ref, V2_CONFIG)
    states = np.zeros((k, 11))
    states[:, :3] = ref[:, step] + rng.normal(0, [0.3, 0.3, 0.05], (k, 3))
    states[:, 3] = rng.uniform(0.5, 14, k)
    states[:, StateIndex.STEERING_ANGLE] = rng.normal(0, 0.05, k)
    _, rate = lqr_track(step, states, ref, vel, curv, V2_CONFIG)
    n_h = V2_CONFIG.lqr.tracking_horizon_steps
    r = min(step + n_h, vel.shape[1] - 1)
    for i in range(k):
        kappa = np.concatenate([curv[i, step:r], np.full(n_h - (r - step), curv[i, r])])
        expect = _explicit_lateral_command(states[i], ref[i, step], vel[i, r], kappa, V2_CONFIG)
        np.testing.assert_allclose(rate[i], expect, rtol=1e-9, atol=1e-12)


def test_simulate_equals_stepwise_tracker():
    rng = np.random.default_rng(3)
    local = np.cumsum(rng.uniform(0, 3, (5, 8, 3)) * [1, 0.2, 0.02], axis=1)
    refs = local_poses_to_samples(_state(6.0), T0, local, 0.5)
    out = simulate(_state(6.0), refs, V2_CONFIG)
    vel, curv = reference_profiles(refs, V2_CONFIG)
    s = np.repeat(_state(6.0)[None], 5, axis=0)
    for i in range(40):
        accel, rate = lqr_track(i, s, refs, vel, curv, V2_CONFIG)
        s = bicycle_propagate(s, accel, rate, V2_CONFIG)
        np.testing.assert_allclose(out[:, i + 1], s, atol=1e-9)
