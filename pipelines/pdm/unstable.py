"""Knife-edge flags: which sub-scores of a candidate sit within rounding of a threshold.

Some outcomes of NAVSIM's metrics hinge on a comparison that the last bit of a float decides. The known case
(issue 6): a track exactly on the ego's heading line gives a unit-vector dot product that rounds to -1.0 or to
-1.0000000000000002 depending on the CPU, and `arccos` of it gives pi or NaN, so NC's "behind" and TTC's
"ahead / behind" classification flip between two builds of unmodified NAVSIM. No implementation can match
NAVSIM on every CPU there. The scorer therefore reports, per candidate, a bitmask `unstable` with one bit per
sub-score whose outcome would change if a deciding quantity moved by the tolerances of `KnifeEdgeConfig`
(`PDMConfig.knife_edge`). A flagged row is a coin flip, not a defect; a row with `unstable == 0` must match
NAVSIM exactly.

What is detected, per bit (only where the change would alter the sub-score):

- 1 no_at_fault_collisions: a box contact within `distance_tol_m` of touching; ego or track speed at the
  stopped threshold; the "behind" test (unit dot within `unit_dot_tol` of -1, angle at 150 deg); the
  front-bumper contact within `distance_tol_m`;
- 2 drivable_area_compliance: none yet (a corner within 1e-9 m of a map-polygon edge; see README);
- 4 driving_direction_compliance: the worst 1 s oncoming progress at the 2 m / 6 m thresholds;
- 8 traffic_light_compliance: the ego box within `distance_tol_m` of touching a red-light polygon (or track);
- 16 ego_progress: the normaliser at the 5 m threshold; a multiplier of the candidate or of PDM-Closed flagged
  where it can change the normaliser; PDM-Closed's own choice flagged in the metric cache (`pdm_closed_unstable`);
- 32 time_to_collision_within_bound: as NC for contacts; the ego speed at the moving threshold; "ahead" (dot at
  +1, angle at 30 deg) and "behind"; the rear axle on an intersection edge;
- 64 lane_keeping: the centre within `distance_tol_m` of the 0.5 m deviation limit;
- 128 history_comfort, 256 comfort (v1): a comfort signal within `comfort_tol` of its bound;
- 512 two_frame_extended_comfort: an RMS difference within `comfort_tol` of its bound.

Not detected (see README): point-in-polygon edges of the map (DAC, the multiple-lanes / oncoming /
intersection flags that NC, DDC and TTC read). The aggregate `score` is unstable when any bit is set.
"""
from __future__ import annotations

import enum

import numpy as np


class Unstable(enum.IntFlag):
    """One bit per sub-score (NAVSIM's result names)."""

    NO_AT_FAULT_COLLISIONS = 1
    DRIVABLE_AREA_COMPLIANCE = 2
    DRIVING_DIRECTION_COMPLIANCE = 4
    TRAFFIC_LIGHT_COMPLIANCE = 8
    EGO_PROGRESS = 16
    TIME_TO_COLLISION_WITHIN_BOUND = 32
    LANE_KEEPING = 64
    HISTORY_COMFORT = 128
    COMFORT = 256
    TWO_FRAME_EXTENDED_COMFORT = 512


#: sub-score name -> bit, e.g. {"no_at_fault_collisions": 1, ...}; written into the Parquet metadata of outputs
UNSTABLE_BITS: dict[str, int] = {flag.name.lower(): int(flag.value) for flag in Unstable}
#: the multiplier sub-scores (their flags can move the EP normaliser)
MULTIPLIER_BITS = (Unstable.NO_AT_FAULT_COLLISIONS | Unstable.DRIVABLE_AREA_COMPLIANCE
                   | Unstable.DRIVING_DIRECTION_COMPLIANCE | Unstable.TRAFFIC_LIGHT_COMPLIANCE)


def unstable_names(mask: int) -> list[str]:
    """The sub-score names of a bitmask, e.g. 33 -> ["no_at_fault_collisions", "time_to_collision_within_bound"]."""
    return [name for name, bit in UNSTABLE_BITS.items() if int(mask) & bit]


def bits(flags: np.ndarray, flag: Unstable) -> np.ndarray:
    """(K,) bool -> (K,) int32 bitmask holding `flag` where True."""
    return np.where(np.asarray(flags, dtype=bool), np.int32(flag), np.int32(0)).astype(np.int32)


def count_unstable(masks: np.ndarray) -> dict[str, int]:
    """Rows with any bit set and rows per sub-score: {"rows": n, "<name>": n, ...} (names with n > 0 only).

    Args:
        masks: (N,) int bitmasks.
    """
    masks = np.asarray(masks, dtype=np.int64).reshape(-1)
    out = {"rows": int(np.count_nonzero(masks))}
    for name, bit in UNSTABLE_BITS.items():
        n = int(np.count_nonzero(masks & bit))
        if n:
            out[name] = n
    return out


def changed(actual: np.ndarray, *variants: np.ndarray) -> np.ndarray:
    """(K,) whether any variant of a per-candidate result differs from the actual one."""
    out = np.zeros(np.shape(actual), dtype=bool)
    for v in variants:
        out |= np.asarray(v) != np.asarray(actual)
    return out


__all__ = ["Unstable", "UNSTABLE_BITS", "MULTIPLIER_BITS", "unstable_names", "bits", "count_unstable", "changed"]
