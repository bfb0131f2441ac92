"""How well a vocabulary covers the expert trajectories: min-ADE and FDE to the nearest entry.

For every expert trajectory e (n, 3) and vocabulary entry v_k (n, 3):

    ADE(e, v_k) = 1/n * sum_j || e_j[x, y] - v_k,j[x, y] ||_2           (metres, positions only)
    FDE(e, v_k) = || e_n[x, y] - v_k,n[x, y] ||_2

The nearest entry is k* = argmin_k ADE(e, v_k) (ties: lowest k); the report gives min-ADE = ADE(e, v_k*)
and min-FDE = FDE(e, v_k*), i.e. the FDE of the ADE-nearest entry (not the smallest FDE over all
entries). The reduction over K is a winner-take-all by ADE. Statistics: mean and percentiles 50/90/99,
overall and per driving command (left, straight, right, unknown; groups without trajectories are left out).
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass

import numpy as np

from pipelines.core.atomic import write_text_atomic
from pipelines.core.errors import ManifestMismatchError

from .trajectories import COMMAND_NAMES

PERCENTILES = (50, 90, 99)
CSV_COLUMNS = ("group", "count", "min_ade_mean_m", "min_ade_p50_m", "min_ade_p90_m", "min_ade_p99_m",
               "min_fde_mean_m", "min_fde_p50_m", "min_fde_p90_m", "min_fde_p99_m", "entries_used")



@dataclass(frozen=True, eq=False)
class Nearest:
    """Per-trajectory nearest vocabulary entry. nearest: (N,) int64; min_ade, min_fde: (N,) float64 m."""

    nearest: np.ndarray
    min_ade: np.ndarray
    min_fde: np.ndarray


@dataclass(frozen=True)
class CoverageRow:
    """Coverage statistics of one group of trajectories (metres)."""

    group: str
    count: int
    min_ade_mean_m: float
    min_ade_p50_m: float
    min_ade_p90_m: float
    min_ade_p99_m: float
    min_fde_mean_m: float
    min_fde_p50_m: float
    min_fde_p90_m: float
    min_fde_p99_m: float
    entries_used: int

    def values(self) -> tuple:
        return tuple(getattr(self, c) for c in CSV_COLUMNS)


def nearest_entries(expert: np.ndarray, vocabulary: np.ndarray, *, chunk_rows: int = 512) -> Nearest:
    """The ADE-nearest vocabulary entry of every expert trajectory.

    Args:
        expert: (N, n, >=2) expert trajectories (x, y, ...).
        vocabulary: (K, n, >=2) entries with the same n.
        chunk_rows: expert rows per block (memory ~ 3 * chunk_rows * K * 8 bytes).
    Returns:
        Nearest with (N,) nearest index, min-ADE and FDE of that entry.
    Raises:
        ManifestMismatchError: the two have different numbers of poses.
    """
    e = np.asarray(expert, dtype=np.float64)[..., :2]        # (N, n, 2)
    v = np.asarray(vocabulary, dtype=np.float64)[..., :2]    # (K, n, 2)
    if e.shape[1] != v.shape[1]:
        raise ManifestMismatchError(f"expert trajectories have {e.shape[1]} poses, the vocabulary {v.shape[1]}",
                                    expected="the same number of poses",
                                    fix="extract with --num-poses equal to the vocabulary's, or rebuild it")
    n_rows, n, k_entries = e.shape[0], e.shape[1], v.shape[0]
    vx, vy = np.ascontiguousarray(v[..., 0].T), np.ascontiguousarray(v[..., 1].T)  # (n, K) each
    nearest = np.empty(n_rows, dtype=np.int64)
    min_ade = np.empty(n_rows)
    min_fde = np.empty(n_rows)
    for start in range(0, n_rows, chunk_rows):
        block = e[start:start + chunk_rows]                                   # (B, n, 2)
        b = len(block)
        total = np.zeros((b, k_entries))                                      # (B, K) sum of distances
        for j in range(n):  # a loop over the n poses keeps (B, K) blocks in cache
            dx = block[:, j, 0, None] - vx[j]                                 # (B, K)
            dy = block[:, j, 1, None] - vy[j]
            last = np.sqrt(dx * dx + dy * dy)                                 # (B, K) distance at pose j
            total += last
        k = total.argmin(axis=1)                                              # (B,) first minimum on ties
        rows = np.arange(b)
        nearest[start:start + b] = k
        min_ade[start:start + b] = total[rows, k] / n
        min_fde[start:start + b] = last[rows, k]
    return Nearest(nearest=nearest, min_ade=min_ade, min_fde=min_fde)


def _row(group: str, nearest: Nearest, mask: np.ndarray) -> CoverageRow:
    ade, fde = nearest.min_ade[mask], nearest.min_fde[mask]
    pa_, pf = np.percentile(ade, PERCENTILES), np.percentile(fde, PERCENTILES)
    return CoverageRow(group=group, count=int(mask.sum()), min_ade_mean_m=float(ade.mean()),
                       min_ade_p50_m=float(pa_[0]), min_ade_p90_m=float(pa_[1]), min_ade_p99_m=float(pa_[2]),
                       min_fde_mean_m=float(fde.mean()), min_fde_p50_m=float(pf[0]), min_fde_p90_m=float(pf[1]),
                       min_fde_p99_m=float(pf[2]), entries_used=int(len(np.unique(nearest.nearest[mask]))))


def coverage_rows(nearest: Nearest, driving_command: np.ndarray) -> list[CoverageRow]:
    """Statistics overall ("all") and per driving command (groups with no trajectory left out).

    Args:
        nearest: per-trajectory results (N rows).
        driving_command: (N,) int index 0..3 (left, straight, right, unknown).
    """
    cmd = np.asarray(driving_command)
    rows = [_row("all", nearest, np.ones(len(cmd), dtype=bool))] if len(cmd) else []
    for i, name in enumerate(COMMAND_NAMES):
        mask = cmd == i
        if mask.any():
            rows.append(_row(name, nearest, mask))
    return rows


def coverage_csv(rows: list[CoverageRow]) -> str:
    """The rows as CSV text (header = CSV_COLUMNS)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([f"{v:.6f}" if isinstance(v, float) else v for v in r.values()])
    return buf.getvalue()


def write_coverage_csv(path, rows: list[CoverageRow]):
    """Write the coverage table as CSV, atomically; returns the path."""
    return write_text_atomic(path, coverage_csv(rows))


__all__ = ["Nearest", "CoverageRow", "nearest_entries", "coverage_rows", "coverage_csv", "write_coverage_csv",
           "PERCENTILES", "CSV_COLUMNS"]
