"""Comfort (v1 C), history comfort (v2 HC) and two-frame extended comfort (v2 EC), vectorised over K.

Reproduces navsim/.../scoring/pdm_comfort_metrics.py (`ego_is_comfortable`,
`ego_is_two_frame_extended_comfort`; v1 = tag v1.1 windows, v2 = main) and PDMScorer
`_calculate_history_comfort` / `_calculate_is_comfortable`, restated from
shared/spec/navsim-metrics.md 3.8-3.11. Savitzky-Golay filters are linear operators
(pipelines.pdm.savgol); every stage is rounded to 8 decimals; comfort bounds are strict.
States are (K, n, 11) rear-axle arrays; times are uniform with spacing dt.
"""
from __future__ import annotations

import numpy as np

from .config import ComfortConfig, PDMConfig
from .context import StateIndex
from .savgol import savgol_matrix
from .simulation import interpolate_poses


def _delta(n: int, dt: float) -> float:
    """mean(diff(arange(n) * dt)), the SG delta exactly as upstream computes it."""
    return float(np.diff(np.arange(n).astype(np.float64) * dt).mean())


def _sg(x: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    n = x.shape[-1]
    w = min(window, n) if window > 0 else n
    return x @ savgol_matrix(n, w, polyorder, deriv, delta if deriv else 1.0)


def phase_unwrap(headings: np.ndarray) -> np.ndarray:
    """headings - 2 pi * cumsum(round(diff / 2 pi)) (upstream `_phase_unwrap`). (..., n) -> (..., n)."""
    two_pi = 2.0 * np.pi
    adj = np.zeros_like(headings)
    adj[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / two_pi), axis=-1)
    return headings - two_pi * adj


def _accel_signal(states: np.ndarray, kind: str, comfort: ComfortConfig, rear_axle_to_center_m: float) -> np.ndarray:
    if kind == "magnitude":
        return np.hypot(states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y])
    if kind == "y" or not comfort.center_acceleration:
        idx = StateIndex.ACCELERATION_X if kind == "x" else StateIndex.ACCELERATION_Y
        return states[..., idx]
    # "center" a_x as written upstream: ax + d * w^2 + d * alpha (both terms on x)
    omega = states[..., StateIndex.ANGULAR_VELOCITY]
    alpha = states[..., StateIndex.ANGULAR_ACCELERATION]
    return states[..., StateIndex.ACCELERATION_X] + rear_axle_to_center_m * omega**2 + rear_axle_to_center_m * alpha


def _bounded(values: list[tuple[np.ndarray, float, float, bool]], tol: float | None
             ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Whether every signal of a candidate lies within its bounds, and (tol given) whether that outcome changes
    when the bounds move by +-tol (a knife edge).

    Args:
        values: (x (K, n), lo, hi, strict) per signal: lo < x < hi when strict, else lo <= x <= hi.
        tol: the knife-edge margin, or None.
    Returns:
        (K,) bool; with tol, also (K,) bool.
    """
    def ok(margin: float) -> np.ndarray:
        out = np.ones(values[0][0].shape[0], dtype=bool)
        for x, lo, hi, strict in values:
            inside = (x > lo + margin) & (x < hi - margin) if strict else (x >= lo + margin) & (x <= hi - margin)
            out &= inside.all(axis=-1)
        return out

    actual = ok(0.0)
    if tol is None:
        return actual
    return actual, ok(-tol) & ~ok(tol)


def is_comfortable(states: np.ndarray, config: PDMConfig, *, return_unstable: bool = False
                   ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """All six comfort checks (spec 3.8) with the version's windows.

    Args:
        states: (K, n, 11) states at uniform 0.1 s spacing.
        config: version config (comfort windows and bounds).
        return_unstable: also say which candidates have a signal within `comfort_tol` of a bound where that
            decides the outcome.
    Returns:
        (K,) bool; with return_unstable also (K,) bool.
    """
    c = config.comfort
    d = c.round_decimals
    n = states.shape[1]
    delta = _delta(n, config.dt_s)
    ra2c = config.vehicle.rear_axle_to_center_m

    def accel(kind: str, window: int) -> np.ndarray:
        return np.round(_sg(_accel_signal(states, kind, c, ra2c), window, c.accel_poly_order), d)

    lon = accel("x", c.accel_window)
    lat = accel("y", c.accel_window)
    jerk_mag = np.round(_sg(accel("magnitude", c.jerk_accel_window), c.jerk_window, c.jerk_poly_order, 1, delta), d)
    jerk_lon = np.round(_sg(accel("x", c.jerk_accel_window), c.jerk_window, c.jerk_poly_order, 1, delta), d)
    yaw = phase_unwrap(states[..., StateIndex.HEADING])
    yaw_acc = np.round(_sg(yaw, c.yaw_window, c.yaw_accel_poly_order, 2, delta), d)
    yaw_rate = np.round(_sg(yaw, c.yaw_window, c.yaw_rate_poly_order, 1, delta), d)
    return _bounded([(lon, c.min_lon_accel_mps2, c.max_lon_accel_mps2, True),
                     (lat, -c.max_abs_lat_accel_mps2, c.max_abs_lat_accel_mps2, True),
                     (jerk_mag, -c.max_abs_mag_jerk_mps3, c.max_abs_mag_jerk_mps3, True),
                     (jerk_lon, -c.max_abs_lon_jerk_mps3, c.max_abs_lon_jerk_mps3, True),
                     (yaw_acc, -c.max_abs_yaw_accel_radps2, c.max_abs_yaw_accel_radps2, True),
                     (yaw_rate, -c.max_abs_yaw_rate_radps, c.max_abs_yaw_rate_radps, True)],
                    config.knife_edge.comfort_tol if return_unstable else None)


def history_states(past_times_us: np.ndarray, past_states: np.ndarray, config: PDMConfig) -> np.ndarray:
    """The HC history (spec 3.10): arange(start, end, 0.1 s) clipped, last one dropped (14 or 15 states).

    Args:
        past_times_us: (N,) knot times (frames -3..0).
        past_states: (N, 11) knot states.
        config: version config.
    Returns:
        (H, 11) interpolated states: x, y, v, a, steering linear; heading angular; rates 0.
    """
    times = np.asarray(past_times_us, dtype=np.int64)
    knots = np.asarray(past_states, dtype=np.float64)
    start, end = int(times[0]), int(times[-1])
    sample = np.clip(np.arange(start, end, config.step_us, dtype=np.int64), start, end)[:-1]
    out = np.zeros((len(sample), knots.shape[1]), dtype=np.float64)
    if len(sample) == 0:
        return out
    pose = interpolate_poses(knots[:, :3], times, sample)
    out[:, :3] = pose
    kt = times.astype(np.float64)
    st = sample.astype(np.float64)
    hi = np.clip(np.searchsorted(kt, st, side="left"), 1, len(kt) - 1)
    lo = hi - 1
    cols = [StateIndex.VELOCITY_X, StateIndex.VELOCITY_Y, StateIndex.ACCELERATION_X, StateIndex.ACCELERATION_Y,
            StateIndex.STEERING_ANGLE]
    ylo, yhi = knots[lo][:, cols], knots[hi][:, cols]
    out[:, cols] = (yhi - ylo) / (kt[hi] - kt[lo])[:, None] * (st - kt[lo])[:, None] + ylo
    return out


def history_comfort(states: np.ndarray, history: np.ndarray | None, config: PDMConfig, *,
                    return_unstable: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """HC (spec 3.10): comfort of [history states] + simulated states; 1 when no history.

    Args:
        states: (K, 41, 11) simulated states.
        history: (H, 11) or None.
        config: version config.
        return_unstable: also the knife-edge flags of `is_comfortable`.
    Returns:
        (K,) float in {0, 1}; with return_unstable also (K,) bool.
    """
    if history is None:
        ones = np.ones(states.shape[0])
        return (ones, np.zeros(states.shape[0], dtype=bool)) if return_unstable else ones
    padded = np.concatenate([np.broadcast_to(history, (states.shape[0],) + history.shape), states], axis=1)
    if not return_unstable:
        return is_comfortable(padded, config).astype(np.float64)
    ok, edge = is_comfortable(padded, config, return_unstable=True)
    return ok.astype(np.float64), edge


def two_frame_extended_comfort(current: np.ndarray, previous: np.ndarray, config: PDMConfig,
                               shift_steps: int | None = None, *, return_unstable: bool = False
                               ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """EC (spec 3.11): RMS differences of smoothed features over the overlap of two consecutive frames.

    Args:
        current: (K, 41, 11) simulated states of this frame.
        previous: (K, 41, 11) or (41, 11) simulated states of the frame 0.5 s earlier.
        config: version config.
        shift_steps: round(dt_frames / 0.1), default 5.
        return_unstable: also say which candidates have an RMS difference within `comfort_tol` of its bound
            where that decides.
    Returns:
        (K,) float in {0, 1}; with return_unstable also (K,) bool.
    """
    ec = config.extended_comfort
    k = shift_steps if shift_steps is not None else ec.default_shift_steps
    prev = np.broadcast_to(previous, current.shape) if previous.ndim == 2 else previous
    a = current[:, : current.shape[1] - k]
    b = prev[:, k:]
    n = a.shape[1]
    delta = _delta(n, config.dt_s)
    dec = config.comfort.round_decimals

    def features(s: np.ndarray) -> list[np.ndarray]:
        mag = np.hypot(s[..., StateIndex.ACCELERATION_X], s[..., StateIndex.ACCELERATION_Y])
        acc = np.round(_sg(mag, ec.accel_window, ec.poly_order), dec)
        jerk = np.round(_sg(acc, ec.jerk_window, ec.poly_order, 1, delta), dec)
        yaw = phase_unwrap(s[..., StateIndex.HEADING])
        yaw_rate = np.round(_sg(yaw, ec.yaw_window, ec.poly_order, 1, delta), dec)
        yaw_acc = np.round(_sg(yaw, ec.yaw_window, ec.poly_order, 2, delta), dec)
        return [acc, jerk, yaw_rate, yaw_acc]

    fa, fb = features(a), features(b)
    bounds = [ec.max_rms_accel_mps2, ec.max_rms_jerk_mps3, ec.max_rms_yaw_rate_radps, ec.max_rms_yaw_accel_radps2]
    rms = [(np.sqrt(np.mean((xa - xb) ** 2, axis=-1))[:, None], -np.inf, bound, False)
           for xa, xb, bound in zip(fa, fb, bounds)]
    if not return_unstable:
        return _bounded(rms, None).astype(np.float64)
    ok, edge = _bounded(rms, config.knife_edge.comfort_tol)
    return ok.astype(np.float64), edge
