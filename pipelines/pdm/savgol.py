"""Savitzky-Golay filtering as precomputed linear operators (no scipy at runtime).

Reproduces `scipy.signal.savgol_filter(x, window, polyorder, deriv, delta, mode='interp', axis=-1)`,
which NAVSIM's comfort metrics call (navsim/.../scoring/pdm_comfort_metrics.py; spec
shared/spec/navsim-metrics.md 3.8). The filter is linear, so for a fixed sequence length n it is a
matrix M (n, n) and y = x @ M. Semantics of mode='interp' (checked against SciPy 1.17.1):
- interior output i is the degree-p least-squares fit over samples i - floor(pos) .. i - floor(pos) + w - 1
  evaluated at i - floor(pos) + pos, with pos = (w - 1) / 2 for odd w and w / 2 - 0.5 for even w
  (the half-sample shift of w = 8);
- the first w // 2 outputs come from the fit over the first w samples evaluated at positions 0 .. w//2 - 1,
  the last w // 2 from the fit over the last w samples at positions w - w//2 .. w - 1.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..core.errors import ConfigError


def _fit_weights(window: int, polyorder: int, deriv: int, delta: float, positions: np.ndarray) -> np.ndarray:
    """Weights of the d-th derivative of the LS polynomial fit over `window` samples at `positions`.

    Args:
        window: number of samples in the fit.
        polyorder: polynomial degree.
        deriv: derivative order.
        delta: sample spacing (s).
        positions: (P,) evaluation positions in sample units, relative to the first sample.
    Returns:
        (P, window) weights w such that value = w @ samples.
    """
    out = np.zeros((len(positions), window), dtype=np.float64)
    if deriv > polyorder:
        return out
    j = np.arange(window, dtype=np.float64)
    for row, u in enumerate(positions):
        # centred Vandermonde: the derivative at the centre is deriv! * coefficient[deriv]
        vander = (j - u)[:, None] ** np.arange(polyorder + 1)[None, :]  # (window, p+1)
        pinv = np.linalg.pinv(vander)  # (p+1, window)
        out[row] = pinv[deriv] * (math.factorial(deriv) / delta**deriv)
    return out


@lru_cache(maxsize=256)
def savgol_matrix(n: int, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """The (n, n) operator M with savgol_filter(x, ..., mode='interp') == x @ M along the last axis.

    Args:
        n: sequence length (window must be <= n).
        window: window length (odd or even).
        polyorder: polynomial order (< window).
        deriv: derivative order.
        delta: sample spacing (s), used only when deriv > 0.
    Returns:
        (n, n) read-only float64 matrix; M[j, i] is the weight of input j in output i.
    Raises:
        ConfigError: window > n or polyorder >= window.
    """
    if window > n or polyorder >= window or window < 1:
        raise ConfigError(
            f"Savitzky-Golay window {window} / polyorder {polyorder} for a sequence of {n} samples",
            expected="polyorder < window <= n",
        )
    half, rem = divmod(window, 2)
    pos = float(half) if rem else half - 0.5
    start_off = int(math.floor(pos))
    m = np.zeros((n, n), dtype=np.float64)
    # interior: one weight vector, shifted
    interior = _fit_weights(window, polyorder, deriv, delta, np.array([pos]))[0]
    for i in range(half, n - half):
        s = i - start_off
        m[s:s + window, i] = interior
    # edges (overwrite)
    head = _fit_weights(window, polyorder, deriv, delta, np.arange(half, dtype=np.float64))  # (half, w)
    m[:window, :half] = head.T
    tail = _fit_weights(window, polyorder, deriv, delta, np.arange(window - half, window, dtype=np.float64))
    m[n - window:, n - half:] = tail.T
    m.setflags(write=False)
    return m


def savgol_filter(x: np.ndarray, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """Savitzky-Golay filter along the last axis, mode='interp' (scipy semantics, see module docstring).

    Args:
        x: (..., n) samples.
        window, polyorder, deriv, delta: as scipy.signal.savgol_filter.
    Returns:
        (..., n) filtered values.
    """
    x = np.asarray(x, dtype=np.float64)
    return x @ savgol_matrix(x.shape[-1], int(window), int(polyorder), int(deriv), float(delta))
