"""Trajectory sampling and the PDM simulation (batch LQR tracker + kinematic bicycle), vectorised over K.

Reproduces, restated (spec shared/spec/navsim-metrics.md sections 1.2-1.8):
- navsim/evaluate/pdm_score.py `transform_trajectory` / `get_trajectory_as_array` with nuPlan's
  `InterpolatedTrajectory` (linear x, y; heading np.unwrap-ed over the knots, interpolated, wrapped to
  [-pi, pi)) and `_get_fixed_timesteps` (float seconds, truncated to integer us);
- PDM `simulation/batch_lqr.py`, `batch_lqr_utils.py` (velocity / curvature least-squares profiles,
  one-step longitudinal and lateral LQR, stopping P controller);
- PDM `simulation/batch_kinematic_bicycle.py` (first-order command lag, explicit Euler).

Frames and units: global frame, metres, radians, integer microseconds for times. States use the
11-column StateIndex layout of pipelines.pdm.context. Only the loop over the 40 simulation steps is
a Python loop; everything is vectorised over candidates K. The same least-squares and LQR quantities
are computed in cheaper exact forms: the curvature fit as a tridiagonal system in the curvatures, the
lateral horizon rollout in closed form from weighted sums of the horizon curvatures.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from pipelines.core.geometry import normalize_angle

from ..core.errors import InvalidTrajectoryError
from .config import PDMConfig
from .context import STATE_SIZE, StateIndex

TWO_PI = 2.0 * np.pi


def principal_value(angle: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi) as nuPlan's `principal_value` does.

    Args:
        angle: (...) radians.
    Returns:
        (...) radians in [-pi, pi).
    """
    return np.mod(angle + np.pi, TWO_PI) - np.pi


# --------------------------------------------------------------------------------------------------
# times and interpolation
# --------------------------------------------------------------------------------------------------


def pose_times_us(t0_us: int, num_poses: int, interval_s: float) -> np.ndarray:
    """Times of an agent trajectory's poses (nuPlan `_get_fixed_timesteps`, truncated to us).

    Args:
        t0_us: current frame time.
        num_poses: n, the poses at t0 + interval, ..., t0 + n * interval.
        interval_s: pose spacing.
    Returns:
        (n',) int64 times (n' = len(np.arange(0, n * interval, interval)), normally n).
    """
    steps = np.arange(0.0, num_poses * interval_s, interval_s) + interval_s
    steps = steps + int(t0_us) * 1e-6
    return (steps * 1e6).astype(np.int64)  # truncation towards zero, as int()


def sample_times_us(t0_us: int, num_samples: int = 41, interval_s: float = 0.1) -> np.ndarray:
    """Sampling times of `get_trajectory_as_array` (0, 0.1, ..., 4.0 s after t0), truncated to us.

    Args:
        t0_us: current frame time.
        num_samples: 41 (horizon 4 s at 0.1 s).
        interval_s: 0.1 s.
    Returns:
        (num_samples,) int64 times (unclipped).
    """
    horizon_s = (num_samples - 1) * interval_s
    times_s = np.arange(0.0, horizon_s + interval_s, interval_s)[:num_samples]
    times_s = times_s + int(t0_us) * 1e-6
    return (times_s * 1e6).astype(np.int64)


def interpolate_poses(knots: np.ndarray, knot_times_us: np.ndarray, sample_times: np.ndarray) -> np.ndarray:
    """Linear interpolation of poses with nuPlan's `InterpolatedTrajectory` semantics.

    x, y: scipy interp1d linear (interval by searchsorted 'left'); heading: np.unwrap over the
    knots, linear, wrapped to [-pi, pi). Sample times are clipped to [first knot, last knot].

    Args:
        knots: (..., N, 3) knot poses (x, y, heading), N >= 2.
        knot_times_us: (N,) increasing knot times.
        sample_times: (S,) sampling times (us).
    Returns:
        (..., S, 3) poses.
    """
    knots = np.asarray(knots, dtype=np.float64)
    kt = np.asarray(knot_times_us, dtype=np.float64)
    st = np.clip(np.asarray(sample_times, dtype=np.int64), int(knot_times_us[0]), int(knot_times_us[-1]))
    st = st.astype(np.float64)
    n = kt.shape[0]
    hi = np.clip(np.searchsorted(kt, st, side="left"), 1, n - 1)  # (S,)
    lo = hi - 1
    values = knots.copy()
    values[..., 2] = np.unwrap(knots[..., 2], axis=-1)
    y_lo = values[..., lo, :]  # (..., S, 3)
    y_hi = values[..., hi, :]
    slope = (y_hi - y_lo) / (kt[hi] - kt[lo])[:, None]
    out = slope * (st - kt[lo])[:, None] + y_lo
    out[..., 2] = principal_value(out[..., 2])
    return out


def interpolate_trajectory(
    initial_state: np.ndarray,
    t0_us: int,
    poses_global: np.ndarray,
    pose_times: np.ndarray,
    sample_times: np.ndarray,
) -> np.ndarray:
    """Sample [initial ego pose] + poses at `sample_times` (spec 1.2 step 4-5).

    Args:
        initial_state: (11,) initial ego state (its x, y, heading is the first knot, at t0).
        t0_us: time of the initial state.
        poses_global: (..., N, 3) global poses.
        pose_times: (N,) their times (us), > t0.
        sample_times: (S,) sampling times (us), clipped to [t0, last pose time].
    Returns:
        (..., S, 3) sampled poses.
    """
    poses_global = np.asarray(poses_global, dtype=np.float64)
    init = np.broadcast_to(np.asarray(initial_state, dtype=np.float64)[:3], poses_global.shape[:-2] + (1, 3))
    knots = np.concatenate([init, poses_global], axis=-2)
    knot_times = np.concatenate([[int(t0_us)], np.asarray(pose_times, dtype=np.int64)])
    return interpolate_poses(knots, knot_times, sample_times)


def relative_to_absolute(local_poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Compose local poses with the origin pose as SE(2) matrices (nuPlan `relative_to_absolute_poses`).

    Args:
        local_poses: (..., n, 3) poses in the origin's frame.
        origin: (3,) global origin pose.
    Returns:
        (..., n, 3) global poses, heading = atan2 of the composed rotation, in (-pi, pi].
    """
    c, s = np.cos(origin[2]), np.sin(origin[2])
    px, py, ph = local_poses[..., 0], local_poses[..., 1], local_poses[..., 2]
    cp, sp = np.cos(ph), np.sin(ph)
    x = c * px - s * py + origin[0]
    y = s * px + c * py + origin[1]
    h = np.arctan2(s * cp + c * sp, c * cp - s * sp)
    return np.stack([x, y, h], axis=-1)


def validate_poses(local_poses: np.ndarray, token: str, num_poses: int | None = None) -> np.ndarray:
    """Check a candidate array (K, n, 3): finite, right shape.

    Args:
        local_poses: (K, n, 3) poses, or (n, 3) for one candidate.
        token: scene token for the error message.
        num_poses: expected n, if the sampling states one.
    Returns:
        (K, n, 3) float64 array.
    Raises:
        InvalidTrajectoryError: wrong shape, wrong number of poses, NaN or inf.
    """
    arr = np.asarray(local_poses, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[1] < 1:
        raise InvalidTrajectoryError(
            f"scene {token}: trajectories of shape {np.shape(local_poses)}",
            expected="(K, n, 3) poses (x, y, heading) in the ego rear-axle frame",
            fix="reshape the candidate array to (K, n, 3)",
        )
    if num_poses is not None and arr.shape[1] != num_poses:
        raise InvalidTrajectoryError(
            f"scene {token}: {arr.shape[1]} poses per trajectory",
            expected=f"{num_poses} poses for the stated sampling",
            fix="pass the sampling (num poses, interval) that matches the trajectories",
        )
    if not np.isfinite(arr).all():
        bad = np.unique(np.nonzero(~np.isfinite(arr))[0])
        raise InvalidTrajectoryError(
            f"scene {token}: NaN/inf poses in candidates {bad[:10].tolist()}"
            + (" ..." if len(bad) > 10 else ""),
            expected="finite poses",
            fix="drop or repair the non-finite trajectories before scoring",
        )
    return arr


def local_poses_to_samples(
    initial_state: np.ndarray,
    t0_us: int,
    local_poses: np.ndarray,
    interval_s: float,
    num_samples: int = 41,
    sample_interval_s: float = 0.1,
) -> np.ndarray:
    """Agent trajectories (ego frame) -> 41 global poses at 10 Hz (spec 1.2).

    Args:
        initial_state: (11,) initial ego state (rear axle, global).
        t0_us: current frame time.
        local_poses: (K, n, 3) poses at t0 + interval, ..., t0 + n * interval, ego rear-axle frame.
        interval_s: pose spacing of the trajectories.
        num_samples: 41.
        sample_interval_s: 0.1.
    Returns:
        (K, num_samples, 3) global poses; a trajectory shorter than the sampling horizon holds its
        last pose, a longer one is cut.
    """
    local_poses = np.asarray(local_poses, dtype=np.float64)
    n = local_poses.shape[-2]
    times = pose_times_us(t0_us, n, interval_s)
    m = min(n, len(times))  # zip() semantics of transform_trajectory
    glob = relative_to_absolute(local_poses[..., :m, :], np.asarray(initial_state, dtype=np.float64)[:3])
    return interpolate_trajectory(initial_state, t0_us, glob, times[:m],
                                  sample_times_us(t0_us, num_samples, sample_interval_s))


def pdm_closed_samples(pdm_closed_poses: np.ndarray, t0_us: int, config: PDMConfig) -> np.ndarray:
    """The cached PDM-Closed trajectory (P poses, 0.1 s apart from t0) sampled to 41 poses (spec 1.2 step 6).

    Args:
        pdm_closed_poses: (P, 3) global poses at t0 + 0.1 s * i.
        t0_us: current frame time.
        config: version config.
    Returns:
        (41, 3) poses.
    """
    p = np.asarray(pdm_closed_poses, dtype=np.float64)
    knot_times = int(t0_us) + config.step_us * np.arange(p.shape[0], dtype=np.int64)
    return interpolate_poses(p, knot_times, sample_times_us(t0_us, config.num_states, config.dt_s))


# --------------------------------------------------------------------------------------------------
# LQR reference profiles
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _profile_design(m: int, dt: float) -> np.ndarray:
    """W (m, m): row j = [dt, dt^2 x j, 0 ...], the design row of displacement j (unit direction)."""
    w = np.zeros((m, m), dtype=np.float64)
    w[:, 0] = dt
    w[:, 1:] = np.tril(np.ones((m, m - 1)), k=-1) * dt**2
    w.setflags(write=False)
    return w


@lru_cache(maxsize=8)
def _velocity_operator(m: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """L (m, m): [v0, a_0..a_{m-2}] = L @ s with s_j the displacement projected on heading j.

    The velocity fit's normal matrix A^T A = sum_j w_j w_j^T does not depend on the headings
    (cos^2 + sin^2 = 1), so the regularised least-squares solution is a fixed linear operator.
    """
    w = _profile_design(m, dt)
    # Upstream quirk (batch_lqr_utils `_make_banded_difference_matrix`): the -I block is *assigned* over
    # the +I block, so the "difference" matrix is -I in its first m-2 columns with a single +1 left at
    # (m-3, m-2). The jerk penalty therefore mostly penalises the accelerations themselves.
    band = np.zeros((m - 2, m - 1))
    band[:, 1:] = np.eye(m - 2)
    band[:, :-1] = -np.eye(m - 2)
    r = np.concatenate([np.zeros((m - 2, 1)), band], axis=1)  # (m-2, m)
    op = np.linalg.pinv(w.T @ w + jerk_penalty * r.T @ r) @ w.T
    op.setflags(write=False)
    return op


def _integrate_profile(initial: np.ndarray, derivatives: np.ndarray, dt: float) -> np.ndarray:
    """initial + [0, cumsum(derivatives * dt)] (batch_lqr_utils profile integration). (K,), (K, M-1) -> (K, M)."""
    cs = np.cumsum(derivatives * dt, axis=-1)
    return initial[:, None] + np.concatenate([np.zeros_like(cs[:, :1]), cs], axis=-1)


def _curvature_fit(velocity: np.ndarray, dtheta: np.ndarray, dt: float, rate_penalty: float,
                   initial_penalty: float) -> np.ndarray:
    """Regularised least-squares curvature profile, solved as a tridiagonal system in the curvatures.

    Upstream fits x = [kappa_0, dkappa_0 .. dkappa_{M-2}] to the heading changes, dtheta_j ~ v_j dt kappa_j
    with kappa_j = kappa_0 + dt sum_{i<j} dkappa_i, penalties initial * kappa_0^2 + rate * sum dkappa_i^2, and
    integrates the solution. The same objective written in kappa (dkappa_i = (kappa_{i+1} - kappa_i) / dt)
    has the tridiagonal normal matrix dt^2 diag(v^2) + initial e0 e0^T + rate / dt^2 D^T D (D: first
    differences), solved here by the Thomas algorithm (an LDL^T factorisation; the matrix is SPD).

    Args:
        velocity: (K, M) velocity profile v_j.
        dtheta: (K, M) heading change of pose j -> j + 1.
        dt: profile step (s).
        rate_penalty, initial_penalty: the curvature-rate and initial-curvature penalties.
    Returns:
        (K, M) curvature kappa_j (1/m).
    """
    k, m = velocity.shape
    off = -rate_penalty / (dt * dt)  # off-diagonal of rate / dt^2 D^T D
    diag = dt * dt * velocity * velocity
    lap = np.full(m, -2.0 * off)
    lap[0] = lap[-1] = -off
    diag = diag + lap[None, :]
    diag[:, 0] += initial_penalty
    rhs = dt * velocity * dtheta
    # forward elimination (columns are contiguous rows of the transposed arrays)
    d_t = np.ascontiguousarray(diag.T)
    r_t = np.ascontiguousarray(rhs.T)
    cp = np.empty((m, k))
    rp = np.empty((m, k))
    cp[0] = off / d_t[0]
    rp[0] = r_t[0] / d_t[0]
    for j in range(1, m):
        den = d_t[j] - off * cp[j - 1]
        cp[j] = off / den
        rp[j] = (r_t[j] - off * rp[j - 1]) / den
    kappa = np.empty((m, k))
    kappa[m - 1] = rp[m - 1]
    for j in range(m - 2, -1, -1):
        kappa[j] = rp[j] - cp[j] * kappa[j + 1]
    return np.ascontiguousarray(kappa.T)


def reference_profiles(reference_poses: np.ndarray, config: PDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and curvature profiles fitted to the reference poses (spec 1.7 "Reference profiles").

    Args:
        reference_poses: (K, 41, 3) poses.
        config: version config.
    Returns:
        velocity (K, 40) m/s and curvature (K, 40) 1/m, one value per pose 0..39.
    """
    lqr = config.lqr
    dt = lqr.discretization_time_s
    diffs = np.diff(reference_poses, axis=1)  # (K, M, 3)
    heading = reference_poses[:, :-1, 2]
    m = diffs.shape[1]
    proj = np.cos(heading) * diffs[..., 0] + np.sin(heading) * diffs[..., 1]  # (K, M)
    sol = proj @ _velocity_operator(m, dt, lqr.jerk_penalty).T  # (K, M)
    velocity = _integrate_profile(sol[:, 0], sol[:, 1:], dt)  # (K, M)

    dtheta = normalize_angle(diffs[..., 2])  # (K, M)
    curvature = _curvature_fit(velocity, dtheta, dt, lqr.curvature_rate_penalty, lqr.initial_curvature_penalty)
    return velocity, curvature


# --------------------------------------------------------------------------------------------------
# tracker and motion model
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=8)
def _lateral_weights(n_h: int, dt: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float, float]]:
    """Constants of the closed-form lateral rollout over an n_h-step horizon.

    With V_j = v + j dt a (j = 0..n_h-1) and g_j = delta0 / L - kappa_j, the rolled-out errors and the
    input response are polynomials in (v, a) whose coefficients are weighted sums of g over the horizon.
    Returns:
        W (n_h, 5): weight vectors [1, j, n-1-j, Q_j + j (n-1-j), j Q_j] (Q_j = sum_{i>j} i) as columns;
        their column sums (5,); (N1, N2, B_vv, B_va, B_aa): sum j, sum j^2 and the input-response sums
        sum j (n-1-j), sum j (Q_j + j (n-1-j)), sum j^2 Q_j.
    """
    j = np.arange(n_h, dtype=np.float64)
    q = np.concatenate([np.cumsum(j[::-1])[::-1][1:], [0.0]])  # Q_j = sum_{i > j} i
    rest = n_h - 1 - j
    w = np.stack([np.ones(n_h), j, rest, q + j * rest, j * q], axis=1)
    w.setflags(write=False)
    sums = w.sum(axis=0)
    sums.setflags(write=False)
    consts = (float(j.sum()), float((j * j).sum()), float((j * rest).sum()), float((j * (q + j * rest)).sum()),
              float((j * j * q).sum()))
    return w, sums, consts


def _curvature_windows(curvature_profile: np.ndarray, n_h: int) -> np.ndarray:
    """Per step i the horizon curvatures kappa[i..i+n_h-1], held at the last profile value. (K, M) -> (K, M, n_h)."""
    m = curvature_profile.shape[1]
    ext = np.concatenate([curvature_profile[:, :m - 1], np.repeat(curvature_profile[:, m - 1:], n_h, axis=1)],
                         axis=1)  # (K, m - 1 + n_h)
    return np.lib.stride_tricks.sliding_window_view(ext, n_h, axis=1)[:, :m]


def _lqr_commands(states: np.ndarray, ref_x: np.ndarray, ref_y: np.ndarray, ref_h: np.ndarray,
                  ref_sin: np.ndarray, ref_cos: np.ndarray, v_ref: np.ndarray, kappa_sums: np.ndarray,
                  config: PDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal and lateral LQR commands of one step from the horizon's curvature sums.

    Args:
        states: (K, 11) current states.
        ref_x, ref_y, ref_h, ref_sin, ref_cos: (K,) reference pose of the step and sin / cos of its heading.
        v_ref: (K,) reference velocity at the end of the horizon.
        kappa_sums: (K, 5) horizon curvatures weighted by the columns of `_lateral_weights`.
        config: version config.
    Returns:
        acceleration command (K,) m/s^2, steering-rate command (K,) rad/s.
    """
    lqr = config.lqr
    dt = lqr.discretization_time_s
    n_h = lqr.tracking_horizon_steps
    inv_wb = 1.0 / config.vehicle.wheel_base_m
    _, w_sums, (n1, n2, b_vv, b_va, b_aa) = _lateral_weights(n_h, dt)
    dx = states[:, StateIndex.X] - ref_x
    dy = states[:, StateIndex.Y] - ref_y
    e_y = dy * ref_cos - dx * ref_sin
    e_h = normalize_angle(states[:, StateIndex.HEADING] - ref_h)
    delta0 = states[:, StateIndex.STEERING_ANGLE]
    v = states[:, StateIndex.VELOCITY_X]

    stop = (v_ref <= lqr.stopping_velocity_mps) & (v <= lqr.stopping_velocity_mps)
    b_lon = n_h * dt
    dv = v - v_ref
    accel_lqr = (-1.0 / (b_lon * lqr.q_longitudinal * b_lon + lqr.r_longitudinal)) * b_lon * lqr.q_longitudinal * dv
    accel = np.where(stop, -lqr.stopping_proportional_gain * dv, accel_lqr)

    # lateral: linearised along V_j = v + j dt a over the horizon; sums of g_j = delta0 / L - kappa_j
    ad = accel_lqr * dt
    d_l = delta0 * inv_wb
    g = d_l[:, None] * w_sums[None, :] - kappa_sums  # (K, 5): sum_j w(j) g_j per weight column
    e1 = e_h + dt * (v * g[:, 0] + ad * g[:, 1])
    e0 = e_y + dt * (e_h * (n_h * v + ad * n1)
                     + dt * (v * v * g[:, 2] + v * ad * g[:, 3] + ad * ad * g[:, 4]))
    e1 = np.arctan2(np.sin(e1), np.cos(e1))
    e2 = np.arctan2(np.sin(delta0), np.cos(delta0))
    dt2_l = dt * dt * inv_wb
    b1 = dt2_l * (v * n1 + ad * n2)
    b0 = dt * dt2_l * (v * v * b_vv + v * ad * b_va + ad * ad * b_aa)
    b2 = n_h * dt
    q0, q1, q2 = lqr.q_lateral
    steer_rate_lqr = -(q0 * b0 * e0 + q1 * b1 * e1 + q2 * b2 * e2) / (q0 * b0 * b0 + q1 * b1 * b1 + q2 * b2 * b2
                                                                     + lqr.r_lateral)
    steer_rate = np.where(stop, 0.0, steer_rate_lqr)
    return accel, steer_rate


def lqr_track(
    step: int,
    states: np.ndarray,
    reference_poses: np.ndarray,
    velocity_profile: np.ndarray,
    curvature_profile: np.ndarray,
    config: PDMConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the batch LQR tracker (spec 1.7 "Per step").

    The lateral error dynamics are rolled over the horizon in closed form (the 3x3 products of the
    linearised model reduce to weighted sums of the horizon curvatures, see `_lateral_weights`).

    Args:
        step: iteration index i (0..39).
        states: (K, 11) current states.
        reference_poses: (K, 41, 3).
        velocity_profile, curvature_profile: (K, 40).
        config: version config.
    Returns:
        acceleration command (K,) m/s^2, steering-rate command (K,) rad/s.
    """
    n_h = config.lqr.tracking_horizon_steps
    num = velocity_profile.shape[1]
    ref = reference_poses[:, step]
    w, _, _ = _lateral_weights(n_h, config.lqr.discretization_time_s)
    kappa_sums = _curvature_windows(curvature_profile, n_h)[:, step] @ w  # (K, 5)
    return _lqr_commands(states, ref[:, 0], ref[:, 1], ref[:, 2], np.sin(ref[:, 2]), np.cos(ref[:, 2]),
                         velocity_profile[:, min(step + n_h, num - 1)], kappa_sums, config)


def bicycle_propagate(states: np.ndarray, accel_cmd: np.ndarray, steer_rate_cmd: np.ndarray,
                      config: PDMConfig) -> np.ndarray:
    """One explicit-Euler step of the kinematic bicycle model with command lag (spec 1.8).

    Args:
        states: (K, 11) current states.
        accel_cmd: (K,) m/s^2.
        steer_rate_cmd: (K,) rad/s.
        config: version config.
    Returns:
        (K, 11) next states.
    """
    dt = config.motion_dt_s
    bic = config.bicycle
    wheel_base = config.vehicle.wheel_base_m
    x, y, h = states[:, StateIndex.X], states[:, StateIndex.Y], states[:, StateIndex.HEADING]
    vx = states[:, StateIndex.VELOCITY_X]
    a = states[:, StateIndex.ACCELERATION_X]
    delta = states[:, StateIndex.STEERING_ANGLE]
    omega = states[:, StateIndex.ANGULAR_VELOCITY]

    a_new = dt / (dt + bic.accel_time_constant_s) * (accel_cmd - a) + a
    delta_ideal = dt * steer_rate_cmd + delta
    delta_lag = dt / (dt + bic.steering_angle_time_constant_s) * (delta_ideal - delta) + delta
    rate_new = (delta_lag - delta) / dt

    out = np.zeros_like(states)
    out[:, StateIndex.X] = x + vx * np.cos(h) * dt
    out[:, StateIndex.Y] = y + vx * np.sin(h) * dt
    out[:, StateIndex.HEADING] = principal_value(h + vx * np.tan(delta) / wheel_base * dt)
    vx_new = vx + a_new * dt
    out[:, StateIndex.VELOCITY_X] = vx_new
    delta_new = np.clip(delta + rate_new * dt, -bic.max_steering_angle_rad, bic.max_steering_angle_rad)
    out[:, StateIndex.STEERING_ANGLE] = delta_new
    omega_new = vx_new * np.tan(delta_new) / wheel_base
    out[:, StateIndex.ANGULAR_VELOCITY] = omega_new
    out[:, StateIndex.ACCELERATION_X] = a_new
    out[:, StateIndex.ANGULAR_ACCELERATION] = (omega_new - omega) / dt
    out[:, StateIndex.STEERING_RATE] = rate_new
    return out


def simulate(initial_state: np.ndarray, reference_poses: np.ndarray, config: PDMConfig) -> np.ndarray:
    """Track K reference trajectories from one initial state (PDM `PDMSimulator.simulate_proposals`).

    Args:
        initial_state: (11,) initial ego state.
        reference_poses: (K, 41, 3) reference poses at 10 Hz (index 0 = t0).
        config: version config.
    Returns:
        (K, 41, 11) simulated states; [:, 0] is the initial state.
    """
    ref = np.asarray(reference_poses, dtype=np.float64)
    k, n, _ = ref.shape
    out = np.empty((k, n, STATE_SIZE), dtype=np.float64)
    out[:, 0] = np.asarray(initial_state, dtype=np.float64)
    velocity, curvature = reference_profiles(ref, config)
    n_h = config.lqr.tracking_horizon_steps
    w, _, _ = _lateral_weights(n_h, config.lqr.discretization_time_s)
    kappa_sums = np.ascontiguousarray(np.moveaxis(_curvature_windows(curvature, n_h) @ w, 1, 0))  # (M, K, 5)
    num = velocity.shape[1]
    v_ref = np.ascontiguousarray(velocity[:, np.minimum(np.arange(n - 1) + n_h, num - 1)].T)  # (n - 1, K)
    ref_t = np.ascontiguousarray(np.moveaxis(ref, 1, 0))  # (n, K, 3)
    ref_sin, ref_cos = np.sin(ref_t[..., 2]), np.cos(ref_t[..., 2])
    for i in range(n - 1):
        r = ref_t[i]
        accel, steer_rate = _lqr_commands(out[:, i], r[:, 0], r[:, 1], r[:, 2], ref_sin[i], ref_cos[i], v_ref[i],
                                          kappa_sums[i], config)
        out[:, i + 1] = bicycle_propagate(out[:, i], accel, steer_rate, config)
    return out
