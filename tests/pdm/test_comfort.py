"""Savitzky-Golay operators (golden vs scipy) and comfort checks."""
import numpy as np
import pytest

from pipelines.pdm.comfort import (
    history_comfort,
    history_states,
    is_comfortable,
    two_frame_extended_comfort,
)
from pipelines.pdm.config import V1_CONFIG, V2_CONFIG
from pipelines.pdm.savgol import savgol_filter, savgol_matrix

scipy_signal = pytest.importorskip("scipy.signal")


@pytest.mark.parametrize("n", [5, 8, 15, 36, 41, 55, 56])
@pytest.mark.parametrize("w,p,d", [(8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2), (5, 2, 2), (41, 2, 0), (41, 2, 1)])
def test_savgol_matches_scipy(n, w, p, d):
    if w > n:
        pytest.skip("window longer than the sequence")
    ref = scipy_signal.savgol_filter(np.eye(n), w, p, deriv=d, delta=0.1, axis=-1)
    np.testing.assert_allclose(savgol_matrix(n, w, p, d, 0.1), ref, atol=1e-9)
    x = np.random.default_rng(n).normal(size=(3, n))
    np.testing.assert_allclose(savgol_filter(x, w, p, d, 0.1),
                               scipy_signal.savgol_filter(x, w, p, deriv=d, delta=0.1, axis=-1), atol=1e-9)


def _states(ax=0.0, yaw_rate=0.0, v=5.0, n=41):
    t = np.arange(n) * 0.1
    s = np.zeros((1, n, 11))
    s[0, :, 0] = v * t
    s[0, :, 2] = yaw_rate * t
    s[0, :, 3] = v
    s[0, :, 5] = ax
    return s


@pytest.mark.parametrize("config", [V1_CONFIG, V2_CONFIG], ids=["v1", "v2"])
def test_comfort_bounds(config):
    assert is_comfortable(_states(ax=2.3), config)[0]
    assert not is_comfortable(_states(ax=2.5), config)[0]  # lon accel > 2.40
    assert is_comfortable(_states(ax=-4.0), config)[0]
    assert not is_comfortable(_states(ax=-4.1), config)[0]  # lon accel < -4.05
    assert is_comfortable(_states(yaw_rate=0.9), config)[0]
    assert not is_comfortable(_states(yaw_rate=1.0), config)[0]  # yaw rate > 0.95
    assert not is_comfortable(_states(yaw_rate=-1.0), config)[0]


def test_v2_center_acceleration_quirk():
    s = _states(ax=1.5, yaw_rate=0.5)
    s[0, :, 9] = 0.9  # angular velocity: v2 lon accel = ax + 1.461 * (w^2 + alpha) = 2.68 > 2.40
    assert not is_comfortable(s, V2_CONFIG)[0]
    assert is_comfortable(s, V1_CONFIG)[0]  # v1 uses the rear-axle ax


def test_history_length_depends_on_span():
    knots = np.zeros((4, 11))
    t = np.array([0, 500_000, 1_000_000, 1_500_000])
    assert len(history_states(t, knots, V2_CONFIG)) == 14
    assert len(history_states(t + np.array([0, 0, 0, 20]), knots, V2_CONFIG)) == 15


def test_history_comfort_none_is_one_and_history_can_break_comfort():
    s = _states()
    assert history_comfort(s, None, V2_CONFIG)[0] == 1.0
    hist = np.zeros((15, 11))
    hist[:, 3] = 5.0
    hist[:, 0] = 5.0 * (np.arange(15) - 15) * 0.1
    assert history_comfort(s, hist, V2_CONFIG)[0] == 1.0
    hist[:, 5] = -6.0  # hard braking in the past
    assert history_comfort(s, hist, V2_CONFIG)[0] == 0.0


def test_extended_comfort():
    cur = _states()
    assert two_frame_extended_comfort(cur, cur[0], V2_CONFIG)[0] == 1.0
    prev = cur.copy()
    prev[..., 5] = 1.0  # acceleration differs by 1 m/s^2 > 0.7
    assert two_frame_extended_comfort(cur, prev, V2_CONFIG)[0] == 0.0
