"""Seeded bootstrap intervals over scenes, paired differences between agents, and spread over seeds.

Every table number is a mean over scenes (NaN cells, i.e. invalid scenes and undefined v2 EC, skipped as
NAVSIM's pandas mean does). Its interval is the percentile bootstrap: B resamples of the N scenes with
replacement, the mean of each, and the (1 - c) / 2 and (1 + c) / 2 quantiles. The resample indices depend
only on (N, seed), so two agents evaluated on the same scenes are resampled identically: `paired_difference`
is then the interval of the per-resample difference, which is what says whether one row beats another.

Several training seeds (S runs of one variant): the point estimate is the mean of the S per-seed means, the
interval bootstraps scenes of the per-scene mean over seeds, and `seed_std` is the standard deviation of the
S per-seed means (ddof 1), i.e. the run-to-run spread.

Shapes: values (N,) or (S, N) float, NaN for missing; indices (B, N) int64.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipelines.core.errors import ConfigError, DataFormatError

_CHUNK = 256  # resamples per block (bounds memory at 256 x N)


@dataclass(frozen=True)
class BootstrapConfig:
    """resamples: B (0 = no intervals); confidence: c in (0, 1); seed: of the resample indices."""

    resamples: int = 1000
    confidence: float = 0.95
    seed: int = 0

    def __post_init__(self) -> None:
        if self.resamples < 0:
            raise ConfigError(f"bootstrap resamples = {self.resamples}", expected=">= 0 (0 = no intervals)")
        if not 0.0 < self.confidence < 1.0:
            raise ConfigError(f"bootstrap confidence = {self.confidence}", expected="in (0, 1), e.g. 0.95")


@dataclass(frozen=True)
class Estimate:
    """A mean with its bootstrap interval; lo/hi NaN without resamples; seed_std NaN with one seed."""

    mean: float
    lo: float = float("nan")
    hi: float = float("nan")
    seed_std: float = float("nan")
    n_seeds: int = 1

    def scaled(self, factor: float) -> "Estimate":
        return Estimate(self.mean * factor, self.lo * factor, self.hi * factor, self.seed_std * factor, self.n_seeds)


def resample_indices(n: int, config: BootstrapConfig) -> np.ndarray:
    """(B, n) int64 scene indices drawn with replacement; identical for equal (n, seed)."""
    rng = np.random.default_rng(config.seed)
    return rng.integers(0, n, size=(config.resamples, n), dtype=np.int64)


def resampled_means(values: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(B,) nan-skipping means of values[indices[b]] (NaN where a resample holds no defined value).

    Args:
        values: (N,) float, NaN where missing.
        indices: (B, N) int64.
    """
    values = np.asarray(values, dtype=np.float64)
    defined = ~np.isnan(values)
    filled = np.where(defined, values, 0.0)
    out = np.empty(indices.shape[0])
    for s in range(0, indices.shape[0], _CHUNK):
        idx = indices[s:s + _CHUNK]                        # (b, N)
        total = filled[idx].sum(axis=1)
        count = defined[idx].sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[s:s + _CHUNK] = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return out


def _nanmean(values: np.ndarray) -> float:
    v = values[~np.isnan(values)]
    return float(v.mean()) if v.size else float("nan")


def _quantiles(samples: np.ndarray, config: BootstrapConfig) -> tuple[float, float]:
    s = samples[~np.isnan(samples)]
    if s.size == 0:
        return float("nan"), float("nan")
    a = (1.0 - config.confidence) / 2.0
    lo, hi = np.quantile(s, [a, 1.0 - a])
    return float(lo), float(hi)


def _as_seeds(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[None]
    if values.ndim != 2:
        raise DataFormatError(f"per-scene values of shape {values.shape}", expected="(N,) or (seeds, N)")
    return values


def _seed_mean(values: np.ndarray) -> np.ndarray:
    """(N,) per-scene mean over seeds, NaN where no seed has a value."""
    defined = ~np.isnan(values)
    count = defined.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, np.where(defined, values, 0.0).sum(axis=0) / np.maximum(count, 1), np.nan)


def estimate(values: np.ndarray, config: BootstrapConfig = BootstrapConfig(),
             indices: np.ndarray | None = None) -> Estimate:
    """Mean over scenes with its bootstrap interval (and the spread over seeds for (S, N) input).

    Args:
        values: (N,) per-scene values or (S, N) one row per training seed (same scenes, same order).
        indices: (B, N) resample indices to share with other rows (default: `resample_indices(N, config)`).
    """
    per_seed = _as_seeds(values)
    seed_means = np.array([_nanmean(v) for v in per_seed])
    point = _nanmean(seed_means)
    spread = float(np.nanstd(seed_means, ddof=1)) if np.sum(~np.isnan(seed_means)) > 1 else float("nan")
    if config.resamples == 0 or per_seed.shape[1] == 0:
        return Estimate(point, seed_std=spread, n_seeds=per_seed.shape[0])
    idx = resample_indices(per_seed.shape[1], config) if indices is None else indices
    lo, hi = _quantiles(resampled_means(_seed_mean(per_seed), idx), config)
    return Estimate(point, lo, hi, spread, per_seed.shape[0])


def paired_difference(a: np.ndarray, b: np.ndarray, config: BootstrapConfig = BootstrapConfig(),
                      indices: np.ndarray | None = None) -> Estimate:
    """mean(a) - mean(b) over the same scenes, with the interval of the per-resample difference.

    Each side's mean skips its own NaN cells (as the table does), so the difference is exactly the
    difference of the two table numbers.

    Args:
        a, b: (N,) or (S, N) per-scene values of two rows, aligned by scene.
    """
    a, b = _as_seeds(a), _as_seeds(b)
    if a.shape[1] != b.shape[1]:
        raise DataFormatError(f"paired rows over {a.shape[1]} and {b.shape[1]} scenes",
                              expected="two rows over the same scenes")
    point = estimate(a, BootstrapConfig(0)).mean - estimate(b, BootstrapConfig(0)).mean
    if config.resamples == 0 or a.shape[1] == 0:
        return Estimate(point)
    idx = resample_indices(a.shape[1], config) if indices is None else indices
    diff = resampled_means(_seed_mean(a), idx) - resampled_means(_seed_mean(b), idx)
    lo, hi = _quantiles(diff, config)
    return Estimate(point, lo, hi)
