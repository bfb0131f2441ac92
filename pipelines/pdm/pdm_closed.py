"""PDM-Closed, the reference planner whose trajectory normalises ego progress (EP).

Reproduces NAVSIM's `PDMClosedPlanner` as the metric cache runs it (one iteration at t0; upstream
`pdm_planner/abstract_pdm_closed_planner.py`, `proposal/pdm_generator.py`, `proposal/batch_idm_policy.py`,
`observation/pdm_observation.py::update`, `observation/pdm_object_manager.py`; identical at main @ 0a380a9
and tag v1.1; shared/spec/navsim-metrics.md 6), as facts restated:

- forecast: the t0 objects (ego type dropped, centres farther than 100 m from the ego centre dropped), the
  nearest 50 vehicles, 25 pedestrians, 10 bicycles and 50 static objects, agents moved at constant speed
  along their heading (reversed when driving backwards); one occupancy map per two 10 Hz steps
  (observation_sample_res 2), so step i shows the forecast at (i // 2) * 0.2 s; red lights from the t0
  status on the *corrected* route; objects intersecting the t0 ego footprint are "collided" and ignored
  (red lights only when the footprint lies within them); upstream's planner keeps that set from scene to
  scene (never reset), dropping remembered tracks from the forecast: `Forecast(remembered=...)`;
- proposals: 3 paths (centerline, and the centerline shifted -1 m and +1 m to the left) x 5 IDM policies
  (target speed = fraction {0.2 .. 1.0} of the starting lane's speed limit, or of 15 m/s), min gap 1 m,
  headway 1.5 s, accel 1.5, decel 3.0, exponent 10, explicit Euler at 0.1 s; ego progress starts at the
  projection of the rear axle on the path, speed at the rear-axle vx; poses are the path at that progress;
- leading agent: refreshed every second step (odd steps copy the previous one, step 1 copies the zero
  initialisation), objects in the driving corridor (path ahead over max target speed x 5 s, buffered by
  half the ego width, square caps) whose centroid projects ahead of the ego; nearest by polygon distance
  from the ego box at the previous pose; its speed projected on the ego heading (0 for static objects and
  red lights); free road: the path end with rear length 2.588 m. The per-step buffer is shared by the
  proposals of one path, as upstream (fields left from an earlier proposal persist);
- the 15 proposals (40 steps) are simulated with the LQR + bicycle and scored with the version's scorer
  (no history, so HC = 1; EP normalised over the 15), the best (first argmax) extended to 50 steps.

As arrays: the 15 proposals advance together, one 10 Hz step at a time (the leading agent of step t needs the
poses of step t - 1); the leading-agent candidates of all (path, map) pairs come from one bulk STRtree query
before the loop, and the distances of all (proposal, candidate ahead) pairs of a step from one shapely call
(`_Generator`). Bit-identical to the per-step implementation it replaced (tests/pdm/reference_pdm_closed.py).

Units: metres, seconds, radians; global frame.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import shapely

from .context import STATE_SIZE, SceneType, ScoringContext
from .metrics import box_corners, polygons_from_corners
from pipelines.core.geometry import normalize_angle

from .route import PATH_MIN_DISTANCE_M, PDMPath, parallel_path

VEHICLE, PEDESTRIAN, BICYCLE = "vehicle", "pedestrian", "bicycle"
DYNAMIC_TYPES = (VEHICLE, PEDESTRIAN, BICYCLE)


@dataclass(frozen=True)
class PDMClosedConfig:
    """NAVSIM's metric-caching PDM-Closed settings (metric_cache_processor.py)."""

    proposal_steps: int = 40
    trajectory_steps: int = 50
    interval_s: float = 0.1
    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    fallback_target_velocity_mps: float = 15.0
    min_gap_to_lead_agent_m: float = 1.0
    headway_time_s: float = 1.5
    accel_max_mps2: float = 1.5
    decel_max_mps2: float = 3.0
    acceleration_exponent: float = 10.0
    lateral_offsets_m: tuple[float, ...] = (-1.0, 1.0)
    leading_agent_update_rate: int = 2
    observation_sample_res: int = 2
    map_radius_m: float = 100.0
    max_vehicles: int = 50
    max_pedestrians: int = 25
    max_bicycles: int = 10
    max_static: int = 50
    ego_half_length_m: float = 2.588
    ego_half_width_m: float = 1.1485
    ego_rear_axle_to_center_m: float = 1.461

    @property
    def observation_steps(self) -> int:
        # extend_observation_for_ttc: max(proposal + 1 s, trajectory) samples
        return max(self.proposal_steps + int(1 / self.interval_s), self.trajectory_steps)


def ego_boxes(poses: np.ndarray, config: PDMClosedConfig = PDMClosedConfig()) -> np.ndarray:
    """(..., 5) ego boxes (centre, heading, length, width) from (..., 3) rear-axle poses."""
    p = np.asarray(poses, dtype=np.float64)
    d = config.ego_rear_axle_to_center_m
    cx = p[..., 0] + d * np.cos(p[..., 2])
    cy = p[..., 1] + d * np.sin(p[..., 2])
    ones = np.ones_like(cx)
    return np.stack([cx, cy, p[..., 2], 2 * config.ego_half_length_m * ones, 2 * config.ego_half_width_m * ones],
                    axis=-1)


@dataclass(frozen=True, eq=False)
class T0Objects:
    """The t0 objects as PDM-Closed sees them (global): boxes (N, 5), velocity (N, 2), names, tokens."""

    boxes: np.ndarray
    velocity: np.ndarray
    names: np.ndarray
    tokens: np.ndarray


class Forecast:
    """PDM-Closed's constant-velocity forecast (PDMObservation.update), as arrays.

    tokens: static, then vehicles, pedestrians, bicycles (each nearest-first), then red lights.
    remembered: tokens PDM-Closed collided with in earlier scenes (upstream's `_collided_track_ids` of a
    reused planner): objects with these track tokens are left out of the forecast, remembered red-light
    tokens keep their polygons but are ignored as leading agents.
    collided: remembered + what this scene appends (objects intersecting the t0 ego footprint; red lights
    only when the footprint lies within them), first-append order, without repeats.
    """

    def __init__(self, ego_pose: np.ndarray, objects: T0Objects, red_ids: Sequence[str], red_polys: Sequence[Any],
                 config: PDMClosedConfig, remembered: Sequence[str] = ()):
        self.config = config
        ego_center = ego_boxes(ego_pose, config)[:2]
        names = np.asarray(objects.names).astype(str)
        boxes = np.asarray(objects.boxes, dtype=np.float64).reshape(-1, 5)
        dist = np.hypot(boxes[:, 0] - ego_center[0], boxes[:, 1] - ego_center[1])
        keep = (names != "ego") & ~(dist > config.map_radius_m)
        if len(remembered):
            keep &= ~np.isin(np.asarray(objects.tokens).astype(str), np.asarray(list(remembered), dtype=str))
        idx_all = np.nonzero(keep)[0]
        self.unique = {str(objects.tokens[i]): int(i) for i in idx_all}
        self.all_boxes, self.all_velocity, self.all_names = boxes, np.asarray(objects.velocity, float), names

        groups = []
        static = idx_all[~np.isin(names[idx_all], DYNAMIC_TYPES)]
        groups.append((static, config.max_static))
        for t, cap in ((VEHICLE, config.max_vehicles), (PEDESTRIAN, config.max_pedestrians),
                       (BICYCLE, config.max_bicycles)):
            groups.append((idx_all[names[idx_all] == t], cap))
        chosen = []
        for idx, cap in groups:
            if len(idx) == 0:
                continue
            order = np.argsort(dist[idx])
            chosen.append(idx[order][:cap])
        sel = np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)
        self.obj_index = sel.astype(np.int64)
        self.n_obj = len(sel)
        self.obj_boxes = boxes[sel]
        vel = self.all_velocity[sel]
        is_dyn = np.isin(names[sel], DYNAMIC_TYPES)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        vel_angle = np.arctan2(vel[:, 1], vel[:, 0])
        head = self.obj_boxes[:, 2]
        forward = np.abs(normalize_angle(head - vel_angle)) < np.pi / 2
        track_heading = np.where(forward, head, normalize_angle(head + np.pi))
        dxy = np.stack([np.cos(track_heading) * speed, np.sin(track_heading) * speed], axis=-1)
        self.obj_dxy = np.where(is_dyn[:, None], dxy, 0.0)
        self.obj_tokens = [str(objects.tokens[i]) for i in sel]
        self.red_tokens = [f"red_light_{i}" for i in red_ids]
        self.red_ids = [str(i) for i in red_ids]
        self.red_polys = np.array(list(red_polys), dtype=object)
        self.tokens = self.obj_tokens + self.red_tokens
        self._corners0 = box_corners(self.obj_boxes)
        n_maps = (config.observation_steps + config.observation_sample_res) // config.observation_sample_res
        self.n_maps = n_maps
        self._all_polys: np.ndarray | None = None
        self._trees: dict[int, shapely.STRtree] = {}

        # collided tracks: intersecting the t0 ego footprint (red lights only when the ego lies within)
        ego_poly = polygons_from_corners(box_corners(ego_boxes(ego_pose, config)))
        polys0 = self.polygons(0)
        hits = self.tree(0).query(ego_poly, predicate="intersects")
        collided = list(dict.fromkeys(str(t) for t in remembered))
        for h in np.sort(hits):
            tok = self.tokens[int(h)]
            if "red_light" in tok and not shapely.within(ego_poly, polys0[int(h)]):
                continue
            collided.append(tok)
        self.collided_order = tuple(dict.fromkeys(collided))
        self.collided = set(self.collided_order)

    def local_index(self, time_idx: int) -> int:
        return time_idx // self.config.observation_sample_res

    def delta_t(self, local_idx: int) -> float:
        return float(local_idx * self.config.observation_sample_res) * self.config.interval_s

    def polygons(self, local_idx: int) -> np.ndarray:
        """(n_poly,) the forecast's polygons at a map index: objects, then red lights."""
        return self.all_polygons()[local_idx]

    def all_polygons(self) -> np.ndarray:
        """(n_maps, n_poly) the polygons of every map index, built at once (shapely objects shared)."""
        if self._all_polys is None:
            dt = np.arange(self.n_maps, dtype=np.float64) * float(self.config.observation_sample_res)
            dt = dt * self.config.interval_s  # (n_maps,) as delta_t
            out = np.empty((self.n_maps, self.n_obj + len(self.red_polys)), dtype=object)
            if self.n_obj:
                corners = self._corners0[None] + dt[:, None, None, None] * self.obj_dxy[None, :, None, :]
                out[:, :self.n_obj] = polygons_from_corners(corners)  # (n_maps, n_obj)
            out[:, self.n_obj:] = self.red_polys[None, :]
            self._all_polys = out
        return self._all_polys

    def tree(self, local_idx: int) -> shapely.STRtree:
        if local_idx not in self._trees:
            self._trees[local_idx] = shapely.STRtree(self.polygons(local_idx), node_capacity=10)
        return self._trees[local_idx]

    def boxes_at(self, local_idx: int) -> np.ndarray:
        """(n_obj, 5) forecast boxes at a map index."""
        b = self.obj_boxes.copy()
        b[:, :2] = b[:, :2] + self.delta_t(local_idx) * self.obj_dxy
        return b


def _idm_propagate(prev: np.ndarray, lead: np.ndarray, target_v: np.ndarray, cfg: PDMClosedConfig) -> np.ndarray:
    """One explicit-Euler IDM step (BatchIDMPolicy.propagate); callers silence floating-point warnings.

    Args:
        prev: (B, 2) progress, velocity; lead: (B, 3) progress, velocity, rear length; target_v: (B,).
    Returns:
        (B, 2).
    """
    x, v = prev[:, 0], prev[:, 1]
    x_lead, v_lead, l_r = lead[:, 0], lead[:, 1], lead[:, 2]
    a, b, s0, T = cfg.accel_max_mps2, cfg.decel_max_mps2, cfg.min_gap_to_lead_agent_m, cfg.headway_time_s
    s_star = s0 + v * T + (v * (v - v_lead)) / (2 * np.sqrt(a * b))
    s_alpha = np.maximum(x_lead - x - l_r, s0)
    v_dot = a * (1 - (v / target_v) ** cfg.acceleration_exponent - (s_star / s_alpha) ** 2)
    v_dot = np.minimum(np.maximum(v_dot, -b), a)  # np.clip(v_dot, -b, a), NaN kept
    out = np.empty_like(prev)
    out[:, 0] = x + cfg.interval_s * v
    out[:, 1] = v + cfg.interval_s * v_dot
    return out


@dataclass(frozen=True, eq=False)
class PDMClosedResult:
    """poses: (51, 3) best trajectory (global, t0 .. 5 s); proposals: (15, 41, 3); scores: (15,); best: int;
    unstable: the choice of `best` sits on a knife edge (`choice_unstable`)."""

    poses: np.ndarray
    proposals: np.ndarray
    simulated: np.ndarray
    scores: np.ndarray
    best: int
    unstable: bool = False


def choice_unstable(normed: Any, proposals: np.ndarray, best: int, pdm_config: Any) -> bool:
    """Whether PDM-Closed's argmax could pick another trajectory in another correct implementation.

    A proposal j with a trajectory different from the best's (a pose more than `same_trajectory_tol_m` apart)
    competes when (a) its score is within `score_tie_tol` of the best's and the tie is not structural, or (b)
    knife-edge sub-scores (`normed.unstable`) of j or of the best let j's highest score reach the best's lowest
    (`scorer.score_bounds`). A tie is structural when the scores and EPs are equal and neither EP is a progress
    ratio within `score_tie_tol` of 1 from two different floats (equal sub-scores, EP clipped at 1 or exactly
    x / x, give bit-identical scores in every implementation); a near tie from two nearly equal progresses
    (e.g. the centerline and a parallel path on a straight road) is decided by rounding.

    Args:
        normed: (P,) SubScores of the proposals, EP normalised in the batch.
        proposals: (P, 41, 3) proposal poses.
        best: index of the chosen proposal.
    """
    from .scorer import score_bounds

    tol = pdm_config.knife_edge.score_tie_tol
    scores = np.asarray(normed.score, dtype=np.float64)
    gap = np.abs(proposals - proposals[best]).reshape(len(proposals), -1).max(axis=1)
    other = gap > pdm_config.knife_edge.same_trajectory_tol_m
    other[best] = False
    if not other.any():
        return False
    z = float(np.max(normed.progress_m * normed.multiplicative_metrics_prod))
    num = normed.progress_m * (normed.multiplicative_metrics_prod if pdm_config.version == "v1" else 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fragile = (z > pdm_config.progress_distance_threshold_m) & (num != z) & (np.abs(num / z - 1.0) <= tol)
    ep = np.asarray(normed.ego_progress)
    structural = (scores == scores[best]) & (ep == ep[best]) & ~fragile & ~fragile[best]
    near = (np.abs(scores - scores[best]) <= tol) & ~structural
    lo, hi = score_bounds(normed, pdm_config)
    overlap = (hi >= lo[best] - tol) & ((normed.unstable != 0) | (normed.unstable[best] != 0))
    return bool(np.any(other & (near | overlap)))


def _ego_polygons(poses: np.ndarray, cfg: PDMClosedConfig) -> np.ndarray:
    """(R,) ego polygons at (R, 3) rear-axle poses: `polygons_from_corners(box_corners(ego_boxes(...)))` with
    the same arithmetic, the trigonometry shared by the four corners."""
    h = poses[:, 2]
    d = cfg.ego_rear_axle_to_center_m
    c, s = np.cos(h), np.sin(h)
    center = np.stack([poses[:, 0] + d * c, poses[:, 1] + d * s], axis=-1)  # (R, 2) as ego_boxes
    hl = 2 * cfg.ego_half_length_m * np.ones(1) / 2.0  # box_corners' halves of ego_boxes' sizes
    hw = 2 * cfg.ego_half_width_m * np.ones(1) / 2.0
    lon = np.concatenate([hl, -hl, -hl, hl])  # FL, RL, RR, FR
    lat = np.concatenate([hw, hw, -hw, -hw])
    h90 = h + np.pi / 2.0
    c90, s90 = np.cos(h90)[:, None], np.sin(h90)[:, None]
    dx = lat * c90 + lon * c[:, None]  # (R, 4), as _translate_lon_lat
    dy = lat * s90 + lon * s[:, None]
    ring = np.empty((len(h), 5, 2))
    ring[:, :4, 0] = center[:, :1] + dx
    ring[:, :4, 1] = center[:, 1:] + dy
    ring[:, 4] = ring[:, 0]
    return shapely.polygons(ring)


class _Generator:
    """PDM-Closed's proposals (PDMGenerator + BatchIDMPolicy) as array operations over the proposals.

    Rows are proposals p = lateral * n_long + longitudinal; a run advances a contiguous set of rows grouped
    by path (G groups of M rows; the rows of a group share one path and, as upstream, one leading-agent
    buffer). Time stays a loop: the leading agent of step t is found from the poses of step t - 1.

    Leading-agent candidates of every (path, map index) are found once, before the loop: the forecast's
    polygons of all map indices in one STRtree, queried with the three corridors (upstream's predicate,
    `intersects` of the prepared corridor), the collided ones removed, their centroids projected on the path.
    The nearest candidate ahead is the first minimum of the distances in upstream's order, the order of the
    map index's own STRtree query: that order is only looked up when two candidates tie.
    """

    def __init__(self, paths: list[PDMPath], forecast: Forecast, initial_state: np.ndarray, target_v: np.ndarray,
                 cfg: PDMClosedConfig):
        self.paths, self.fc, self.cfg = paths, forecast, cfg
        n_long = len(target_v)
        self.n_long = n_long
        n_lat = len(paths)
        n = n_lat * n_long
        steps = cfg.trajectory_steps + 1
        self.states = np.zeros((n, steps, 3))
        self.idm = np.zeros((n, steps, 2))
        self.lead = np.zeros((n, steps, 3))
        self.target_v = np.tile(np.asarray(target_v, dtype=np.float64), n_lat)
        self.max_target_v = float(np.max(target_v))
        self.init_pose = initial_state[:3]
        self.init_v = float(initial_state[3])
        self.row_lat = np.repeat(np.arange(n_lat), n_long)
        # the paths' vertices concatenated: path l is rows off[l] .. off[l] + n_vert[l] - 1 of the flat arrays
        self._n_vert = np.array([len(pa.progress) for pa in paths], dtype=np.int64)
        self._off = np.concatenate([[0], np.cumsum(self._n_vert)[:-1]]).astype(np.int64)
        self._prog_flat = np.concatenate([pa.progress for pa in paths])
        self._states_flat = np.concatenate([pa.states for pa in paths])
        self._lengths = np.array([pa.length for pa in paths], dtype=np.float64)
        self._linestrings = np.array([pa.linestring for pa in paths], dtype=object)
        self.corridors: np.ndarray | None = None
        self._cands: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        fc = forecast
        tokens = fc.tokens
        n_poly = len(tokens)
        self._usable = np.array([tok not in fc.collided for tok in tokens], dtype=bool)
        self._is_red = np.array(["red_light" in tok for tok in tokens], dtype=bool)
        # the speed a candidate would lead with (`_lead_velocity`): speed at t0, heading at t0, moving or not
        src = fc.obj_index
        self._lead_moving = np.zeros(n_poly, dtype=bool)
        self._lead_speed = np.zeros(n_poly)
        self._lead_heading = np.zeros(n_poly)
        if fc.n_obj:
            names = fc.all_names[src]
            self._lead_moving[:fc.n_obj] = np.isin(names, DYNAMIC_TYPES) | (names == "ego")
            vel = fc.all_velocity[src]
            self._lead_speed[:fc.n_obj] = np.hypot(vel[:, 0], vel[:, 1])
            self._lead_heading[:fc.n_obj] = fc.all_boxes[src, 2]

    def lateral(self, p: int) -> int:
        return p // self.n_long

    def _interpolate(self, lay: "_Layout", distances: np.ndarray) -> np.ndarray:
        """(R, 3) poses of the layout's rows at arc lengths (R,) on their paths (`PDMPath.interpolate`)."""
        d = np.minimum(np.maximum(distances, PATH_MIN_DISTANCE_M), lay.length)  # np.clip's arithmetic
        idx = np.empty(len(d), dtype=np.int64)
        for lat, sl in lay.slices:
            o = self._off[lat]
            idx[sl] = np.searchsorted(self._prog_flat[o:o + self._n_vert[lat]], d[sl])
        hi = np.minimum(np.maximum(idx, 1), lay.n_vert_m1) + lay.off
        lo = hi - 1
        x, st = self._prog_flat, self._states_flat
        slope = (st[hi] - st[lo]) / (x[hi] - x[lo])[..., None]
        out = slope * (d - x[lo])[..., None] + st[lo]
        out[..., 2] = normalize_angle(out[..., 2])
        out[np.isnan(out)] = 0.0
        return out

    def init(self) -> None:
        """Progress 0 = the rear axle projected on each path, speed = the rear-axle vx; the corridors; the
        leading-agent candidates of every map index."""
        cfg = self.cfg
        point = shapely.Point(self.init_pose[0], self.init_pose[1])
        prog = np.asarray(shapely.line_locate_point(self._linestrings, point), dtype=np.float64)  # (L,)
        lay = self.layout(np.arange(len(self.row_lat)), len(self.paths))
        self.idm[:, 0, 0] = prog[self.row_lat]
        self.idm[:, 0, 1] = self.init_v
        with np.errstate(invalid="ignore", divide="ignore"):
            self.states[:, 0] = self._interpolate(lay, self.idm[:, 0, 0])
        lines = []
        for lat, path in enumerate(self.paths):
            start = self.idm[lat * self.n_long, 0, 0]
            end = start + abs(self.max_target_v) * cfg.trajectory_steps * cfg.interval_s
            lines.append(path.substring(start, end))
        # quad_segs 16: the default of the geometry method upstream calls (the function's is 8)
        self.corridors = shapely.buffer(np.array(lines, dtype=object), cfg.ego_half_width_m, quad_segs=16,
                                        cap_style="square")
        self._find_candidates()

    def _find_candidates(self) -> None:
        """Per map index 1 .. n_maps - 1: (L, H) polygon index and centroid progress (-inf where unused)."""
        fc, n_lat = self.fc, len(self.paths)
        polys = fc.all_polygons()[1:]  # (n_maps - 1, n_poly)
        n_loc, n_poly = polys.shape
        empty = (np.zeros((n_lat, 0), dtype=np.int64), np.zeros((n_lat, 0)))
        self._cands = {loc: empty for loc in range(1, n_loc + 1)}
        if n_poly == 0:
            return
        flat = polys.reshape(-1)
        q_lat, q_flat = shapely.STRtree(flat, node_capacity=10).query(self.corridors, predicate="intersects")
        q_loc, q_hit = np.divmod(q_flat, n_poly)
        keep = self._usable[q_hit]
        q_lat, q_loc, q_hit, q_flat = q_lat[keep], q_loc[keep], q_hit[keep], q_flat[keep]
        if len(q_lat) == 0:
            return
        # a polygon that does not move (red lights, objects at rest) has the same centroid on every map:
        # projected once per path
        const = np.ones(n_poly, dtype=bool)
        const[:fc.n_obj] = np.all(fc.obj_dxy == 0.0, axis=1)
        geom_key = np.where(const[q_hit], q_hit, n_poly + q_flat)
        _, first, inverse = np.unique(q_lat * (n_poly * (n_loc + 1)) + geom_key, return_index=True,
                                      return_inverse=True)
        pr = shapely.line_locate_point(self._linestrings[q_lat[first]], shapely.centroid(flat[q_flat[first]]))
        pr = pr[inverse.reshape(-1)]
        order = np.lexsort((q_hit, q_lat, q_loc))
        q_lat, q_loc, q_hit, pr = q_lat[order], q_loc[order], q_hit[order], pr[order]
        key = q_loc * n_lat + q_lat
        counts = np.bincount(key, minlength=n_loc * n_lat).reshape(n_loc, n_lat)
        starts = np.concatenate([[0], np.cumsum(counts.reshape(-1))])
        col = np.arange(len(key)) - starts[key]
        for loc in np.unique(q_loc):
            width = int(counts[loc].max())
            hit = np.zeros((n_lat, width), dtype=np.int64)
            prog = np.full((n_lat, width), -np.inf)
            m = slice(starts[loc * n_lat], starts[(loc + 1) * n_lat])
            hit[q_lat[m], col[m]] = q_hit[m]
            prog[q_lat[m], col[m]] = pr[m]
            self._cands[int(loc) + 1] = (hit, prog)

    def layout(self, rows: np.ndarray, groups: int) -> "_Layout":
        lat = self.row_lat[rows]
        slices = []
        for g in range(groups):
            m = len(rows) // groups
            slices.append((int(lat[g * m]), slice(g * m, (g + 1) * m)))
        if len(rows) and not np.array_equal(rows, np.arange(rows[0], rows[0] + len(rows))):
            raise ValueError(f"generator rows must be contiguous, got {rows.tolist()}")
        return _Layout(rows, slice(int(rows[0]), int(rows[0]) + len(rows)), groups, lat, slices,
                       self._lengths[lat], self._n_vert[lat] - 1, self._off[lat], np.tile(np.arange(len(rows) // groups), groups))

    def _first_in_tree_order(self, local: int, lat: int, cand: np.ndarray, dist: np.ndarray) -> int:
        """Upstream's argmin over tied candidates: the first, in the map's STRtree query order, of the NaN
        distances, else of the minimal ones. cand: (C,) polygon indices ahead; dist: (C,) their distances."""
        pick = np.isnan(dist) if np.isnan(dist).any() else dist == np.min(dist)
        chosen = set(cand[pick].tolist())
        for h in self.fc.tree(local).query(self.corridors[lat], predicate="intersects"):
            if int(h) in chosen:
                return int(h)
        raise AssertionError("a tied candidate missing from the map's STRtree query")  # pragma: no cover

    def update_leading(self, lay: "_Layout", t: int) -> None:
        """lead[rows, t]: (progress, speed, rear length) of the leading agent (the group's shared buffer)."""
        cfg, fc, rows = self.cfg, self.fc, lay.sl
        if t % cfg.leading_agent_update_rate != 0:
            self.lead[rows, t] = self.lead[rows, t - 1]
            return
        local = fc.local_index(t)
        hit, prog = self._cands[local]
        lat = lay.lat
        cur = self.idm[rows, t - 1, 0]  # (R,)
        ahead = prog[lat] > cur[:, None]  # (R, H)
        any_ahead = ahead.any(axis=1)
        buf0 = lay.length.copy()
        n_rows = len(lay.rows)
        is_a = np.zeros(n_rows, dtype=bool)  # a leading object that sets the speed
        v_sel = np.zeros(n_rows)
        if any_ahead.any():
            rr = np.nonzero(any_ahead)[0]
            r_i, c_i = np.nonzero(ahead[rr])
            prev = self.states[lay.rows[rr], t - 1]  # (A, 3)
            ego = _ego_polygons(prev, cfg)
            h_pair = hit[lat[rr][r_i], c_i]
            d = np.full((len(rr), ahead.shape[1]), np.inf)
            d[r_i, c_i] = shapely.distance(ego[r_i], fc.polygons(local)[h_pair])
            j = np.argmin(d, axis=1)
            dmin = d[np.arange(len(rr)), j]
            h_sel = hit[lat[rr], j]
            ties = (np.count_nonzero(d == dmin[:, None], axis=1) > 1) | np.isnan(dmin)
            for a in np.nonzero(ties)[0]:
                sel = ahead[rr[a]]
                h_sel[a] = self._first_in_tree_order(local, int(lat[rr[a]]), hit[lat[rr[a]]][sel], d[a][sel])
                dmin[a] = d[a][sel][hit[lat[rr[a]]][sel] == h_sel[a]][0]
            buf0[rr] = cur[rr] + dmin
            is_a[rr] = ~self._is_red[h_sel]
            rel = normalize_angle(self._lead_heading[h_sel] - prev[:, 2])
            v_sel[rr] = np.where(self._lead_moving[h_sel], self._lead_speed[h_sel] * np.cos(rel), 0.0)
        # the buffer a group's rows share: speed from the last row that set it, rear length once a row had none
        g, m = lay.groups, n_rows // lay.groups
        pos = np.where(is_a, lay.pos, -1).reshape(g, m)
        last = np.maximum.accumulate(pos, axis=1)
        base = (np.arange(g) * m)[:, None]
        buf1 = np.where(last >= 0, v_sel[np.maximum(last, 0) + base], 0.0).reshape(-1)
        free = np.logical_or.accumulate((~any_ahead).reshape(g, m), axis=1).reshape(-1)
        self.lead[rows, t, 0] = buf0
        self.lead[rows, t, 1] = buf1
        self.lead[rows, t, 2] = np.where(free, cfg.ego_half_length_m, 0.0)

    def run(self, rows: np.ndarray, groups: int, t_from: int, t_to: int) -> None:
        """Steps t_from .. t_to (inclusive) of `rows` (contiguous, in groups of equal size sharing a path)."""
        lay = self.layout(np.asarray(rows, dtype=np.int64), groups)
        sl = lay.sl
        target_v = self.target_v[sl]
        with np.errstate(all="ignore"):
            for t in range(t_from, t_to + 1):
                self.update_leading(lay, t)
                self.idm[sl, t] = _idm_propagate(self.idm[sl, t - 1], self.lead[sl, t], target_v, self.cfg)
                self.states[sl, t] = self._interpolate(lay, self.idm[sl, t, 0])


@dataclass(frozen=True, eq=False)
class _Layout:
    """Rows of a generator run and their per-row path data: rows (R,) (= sl), groups G, lat (R,), slices [(lat, rows
    of the group)], length (R,), n_vert_m1 (R,), off (R,), pos (R,) position within the group."""

    rows: np.ndarray
    sl: slice
    groups: int
    lat: np.ndarray
    slices: list
    length: np.ndarray
    n_vert_m1: np.ndarray
    off: np.ndarray
    pos: np.ndarray


def pdm_closed_context(base: ScoringContext, forecast: Forecast, cfg: PDMClosedConfig,
                       num_steps: int) -> ScoringContext:
    """A ScoringContext holding PDM-Closed's forecast as its observation (collided tracks removed)."""
    keep = np.array([tok not in forecast.collided for tok in forecast.obj_tokens], dtype=bool)
    obj_ids = np.nonzero(keep)[0]
    n = len(obj_ids)
    res = forecast.config.observation_sample_res
    # (T,) each step's map time, delta_t of forecast.local_index(step)
    dt = (np.arange(num_steps) // res * res).astype(np.float64) * forecast.config.interval_s
    boxes = np.repeat(forecast.obj_boxes[obj_ids][None], num_steps, axis=0)  # (T, n, 5), as boxes_at per step
    boxes[:, :, :2] = boxes[:, :, :2] + dt[:, None, None] * forecast.obj_dxy[obj_ids][None]
    src = forecast.obj_index[obj_ids]
    names = forecast.all_names[src]
    is_agent = np.isin(names, DYNAMIC_TYPES + ("ego",))
    red_n = len(forecast.red_tokens)
    return dataclasses.replace(
        base,
        num_obs_steps=num_steps,
        obj_step=np.repeat(np.arange(num_steps, dtype=np.int64), n),
        obj_track=np.tile(np.arange(n, dtype=np.int64), num_steps),
        obj_box=boxes.reshape(-1, 5),
        track_tokens=np.array([forecast.obj_tokens[i] for i in obj_ids], dtype=object),
        track_is_agent=is_agent,
        track_velocity=np.where(is_agent[:, None], forecast.all_velocity[src], 0.0),
        track_type=names.astype(object),
        red_step=np.repeat(np.arange(num_steps), red_n).astype(np.int64),
        red_lane_connector=np.tile(np.array(forecast.red_ids, dtype=object), num_steps),
        red_polygons=np.tile(forecast.red_polys, num_steps) if red_n else np.zeros(0, dtype=object),
        human_future=None,
        scene_type=SceneType.SYNTHETIC,
    )


def run_pdm_closed(initial_state: np.ndarray, centerline: PDMPath, speed_limit_mps: float | None,
                   forecast: Forecast, base_context: ScoringContext, pdm_config: Any,
                   cfg: PDMClosedConfig = PDMClosedConfig()) -> PDMClosedResult:
    """Generate, simulate and score PDM-Closed's 15 proposals; extend the best to 5 s.

    Args:
        initial_state: (11,) initial ego state (rear axle).
        centerline: the PDM centerline.
        speed_limit_mps: speed limit of the starting lane (None -> fallback 15 m/s).
        forecast: the t0 forecast (objects + t0 red lights of the corrected route).
        base_context: the scene's context (map, centerline, route lanes) used for scoring.
        pdm_config: the version's PDMConfig (scorer constants).
    Returns:
        PDMClosedResult with poses (51, 3).
    """
    from . import scorer as _scorer
    from . import simulation as _simulation

    raw_path = centerline.raw
    paths = [centerline] + [PDMPath(parallel_path(raw_path, off)) for off in cfg.lateral_offsets_m]
    fractions = np.asarray(cfg.speed_limit_fractions, dtype=np.float64)
    limit = cfg.fallback_target_velocity_mps if speed_limit_mps is None else float(speed_limit_mps)
    target_v = fractions * limit
    gen = _Generator(paths, forecast, np.asarray(initial_state, dtype=np.float64), target_v, cfg)
    gen.init()
    gen.run(np.arange(len(paths) * len(fractions)), len(paths), 1, cfg.proposal_steps)
    proposals = gen.states[:, :cfg.proposal_steps + 1].copy()

    simulated = _simulation.simulate(np.asarray(initial_state, dtype=np.float64), proposals, pdm_config)
    inner_cfg = _internal_config(pdm_config, cfg)
    ctx = pdm_closed_context(base_context, forecast, cfg, cfg.observation_steps + 1)
    sub = _scorer.score_states(ctx, simulated, inner_cfg, history=False)
    normed = _scorer.normalize_in_batch(sub, inner_cfg)
    scores = np.asarray(normed.score, dtype=np.float64)
    best = int(np.argmax(scores))
    unstable = choice_unstable(normed, proposals, best, inner_cfg)
    gen.run(np.array([best]), 1, cfg.proposal_steps + 1, cfg.trajectory_steps)
    return PDMClosedResult(gen.states[best].copy(), proposals, simulated, scores, best, unstable)


def _internal_config(pdm_config: Any, cfg: PDMClosedConfig) -> Any:
    """The version's scorer config, without the log-replay removal (PDM-Closed ignores collided ids itself)."""
    changes = {}
    for name, value in (("remove_initial_overlaps", False), ("human_penalty_filter", False),
                        ("num_obs_steps", cfg.observation_steps + 1)):
        if hasattr(pdm_config, name):
            changes[name] = value
    return dataclasses.replace(pdm_config, **changes) if changes else pdm_config


__all__ = ["PDMClosedConfig", "Forecast", "T0Objects", "PDMClosedResult", "run_pdm_closed", "choice_unstable",
           "ego_boxes", "STATE_SIZE"]
