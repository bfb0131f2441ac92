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

from .route import PDMPath, parallel_path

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
        self._polys: dict[int, np.ndarray] = {}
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
        if local_idx not in self._polys:
            corners = self._corners0 + self.delta_t(local_idx) * self.obj_dxy[:, None, :]
            objs = polygons_from_corners(corners) if self.n_obj else np.zeros(0, dtype=object)
            self._polys[local_idx] = np.concatenate([objs, self.red_polys]).astype(object)
        return self._polys[local_idx]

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
    """One explicit-Euler IDM step (BatchIDMPolicy.propagate).

    Args:
        prev: (B, 2) progress, velocity; lead: (B, 3) progress, velocity, rear length; target_v: (B,).
    Returns:
        (B, 2).
    """
    x, v = prev[:, 0], prev[:, 1]
    x_lead, v_lead, l_r = lead[:, 0], lead[:, 1], lead[:, 2]
    a, b, s0, T = cfg.accel_max_mps2, cfg.decel_max_mps2, cfg.min_gap_to_lead_agent_m, cfg.headway_time_s
    with np.errstate(all="ignore"):
        s_star = s0 + v * T + (v * (v - v_lead)) / (2 * np.sqrt(a * b))
        s_alpha = np.maximum(x_lead - x - l_r, s0)
        v_dot = a * (1 - (v / target_v) ** cfg.acceleration_exponent - (s_star / s_alpha) ** 2)
    v_dot = np.clip(v_dot, -b, a)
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


class _Generator:
    def __init__(self, paths: list[PDMPath], forecast: Forecast, initial_state: np.ndarray, target_v: np.ndarray,
                 cfg: PDMClosedConfig):
        self.paths, self.fc, self.cfg = paths, forecast, cfg
        n_long = len(target_v)
        self.n_long = n_long
        n = len(paths) * n_long
        steps = cfg.trajectory_steps + 1
        self.states = np.zeros((n, steps, 3))
        self.idm = np.zeros((n, steps, 2))
        self.lead = np.zeros((n, steps, 3))
        self.target_v = np.tile(np.asarray(target_v, dtype=np.float64), len(paths))
        self.max_target_v = float(np.max(target_v))
        self.corridors: dict[int, Any] = {}
        self.init_pose = initial_state[:3]
        self.init_v = float(initial_state[3])

    def lateral(self, p: int) -> int:
        return p // self.n_long

    def init(self, batch: list[int]) -> None:
        path = self.paths[self.lateral(batch[0])]
        prog = float(path.project(shapely.Point(self.init_pose[0], self.init_pose[1])))
        self.idm[batch, 0, 0] = prog
        self.idm[batch, 0, 1] = self.init_v
        self.states[batch, 0] = path.interpolate([prog])[0]

    def corridor(self, p: int):
        lat = self.lateral(p)
        if lat not in self.corridors:
            path = self.paths[lat]
            start = self.idm[p, 0, 0]
            end = start + abs(self.max_target_v) * self.cfg.trajectory_steps * self.cfg.interval_s
            line = path.substring(start, end)
            self.corridors[lat] = line.buffer(self.cfg.ego_half_width_m, cap_style="square")
        return self.corridors[lat]

    def update_leading(self, batch: list[int], t: int) -> None:
        if t % self.cfg.leading_agent_update_rate != 0:
            self.lead[batch, t] = self.lead[batch, t - 1]
            return
        fc = self.fc
        path = self.paths[self.lateral(batch[0])]
        local = fc.local_index(t)
        polys = fc.polygons(local)
        hits = fc.tree(local).query(self.corridor(batch[0]), predicate="intersects")
        hits = [int(h) for h in hits if fc.tokens[int(h)] not in fc.collided]
        if hits:
            obj_prog = np.asarray(path.project(shapely.centroid(polys[hits])), dtype=np.float64)
        else:
            obj_prog = np.zeros(0)
        buf = np.zeros(3)
        ego_polys = None
        if hits:  # ego boxes at the previous poses, built once for the batch
            ego_polys = polygons_from_corners(box_corners(ego_boxes(self.states[batch, t - 1], self.cfg)))
        for bi, p in enumerate(batch):
            cur = self.idm[p, t - 1, 0]
            ahead = [h for h, pr in zip(hits, obj_prog) if pr > cur]
            if ahead:
                pose = self.states[p, t - 1]
                d = shapely.distance(ego_polys[bi], polys[ahead])
                j = int(np.argmin(d))
                h = ahead[j]
                buf[0] = cur + d[j]
                if "red_light" not in fc.tokens[h]:
                    buf[1] = self._lead_velocity(pose[2], h)
            else:
                buf[0] = self.paths[self.lateral(p)].length
                buf[2] = self.cfg.ego_half_length_m
            self.lead[p, t] = buf

    def _lead_velocity(self, ego_heading: float, h: int) -> float:
        fc = self.fc
        i = fc.obj_index[h]
        if fc.all_names[i] not in DYNAMIC_TYPES and fc.all_names[i] != "ego":
            return 0.0
        v = fc.all_velocity[i]
        rel = normalize_angle(fc.all_boxes[i, 2] - ego_heading)
        return float(np.hypot(v[0], v[1]) * np.cos(rel))

    def step(self, batch: list[int], t: int) -> None:
        self.update_leading(batch, t)
        self.idm[batch, t] = _idm_propagate(self.idm[batch, t - 1], self.lead[batch, t], self.target_v[batch],
                                            self.cfg)
        path = self.paths[self.lateral(batch[0])]
        self.states[batch, t] = path.interpolate(self.idm[batch, t, 0])


def pdm_closed_context(base: ScoringContext, forecast: Forecast, cfg: PDMClosedConfig,
                       num_steps: int) -> ScoringContext:
    """A ScoringContext holding PDM-Closed's forecast as its observation (collided tracks removed)."""
    keep = np.array([tok not in forecast.collided for tok in forecast.obj_tokens], dtype=bool)
    obj_ids = np.nonzero(keep)[0]
    steps, tracks, boxes = [], [], []
    for i in range(num_steps):
        b = forecast.boxes_at(forecast.local_index(i))[obj_ids]
        steps.append(np.full(len(obj_ids), i))
        tracks.append(np.arange(len(obj_ids)))
        boxes.append(b)
    src = forecast.obj_index[obj_ids]
    names = forecast.all_names[src]
    is_agent = np.isin(names, DYNAMIC_TYPES + ("ego",))
    red_n = len(forecast.red_tokens)
    return dataclasses.replace(
        base,
        num_obs_steps=num_steps,
        obj_step=np.concatenate(steps).astype(np.int64) if steps else np.zeros(0, np.int64),
        obj_track=np.concatenate(tracks).astype(np.int64) if tracks else np.zeros(0, np.int64),
        obj_box=np.concatenate(boxes) if boxes else np.zeros((0, 5)),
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
    n_long = len(fractions)
    for lat in range(len(paths)):
        batch = list(range(lat * n_long, (lat + 1) * n_long))
        gen.init(batch)
        for t in range(1, cfg.proposal_steps + 1):
            gen.step(batch, t)
    proposals = gen.states[:, :cfg.proposal_steps + 1].copy()

    simulated = _simulation.simulate(np.asarray(initial_state, dtype=np.float64), proposals, pdm_config)
    inner_cfg = _internal_config(pdm_config, cfg)
    ctx = pdm_closed_context(base_context, forecast, cfg, cfg.observation_steps + 1)
    sub = _scorer.score_states(ctx, simulated, inner_cfg, history=False)
    normed = _scorer.normalize_in_batch(sub, inner_cfg)
    scores = np.asarray(normed.score, dtype=np.float64)
    best = int(np.argmax(scores))
    unstable = choice_unstable(normed, proposals, best, inner_cfg)
    for t in range(cfg.proposal_steps + 1, cfg.trajectory_steps + 1):
        gen.step([best], t)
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
