"""NAVSIM's PDM sub-metrics as pure functions over arrays (candidates K x steps T).

Reproduces `PDMScorer` (navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py, v1 = tag
v1.1, v2 = main @ 0a380a9) and `get_collision_type` (pdm_scorer_utils.py), restated from
shared/spec/navsim-metrics.md sections 2.2-2.4 and 3.1-3.7:
- ego area flags (multiple lanes, non-drivable, oncoming) with strict point-in-polygon;
- NC with collision classification and the per-candidate ignore-set semantics, DAC, DDC, TLC,
  raw progress, TTC (its own ignore set, t outer / offset inner), LK.
The sequential ignore-set loops of upstream reduce to "the first (step[, offset]) at which a track
touches the ego decides": all intersecting (k, t, object) pairs are found at once (numpy bounding-box
prefilter, then shapely `intersects`), sorted, and only each (candidate, track)'s first pair is
classified. Geometry: global frame, metres, radians. Returned scores are (K,) float64.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import shapely

from .config import PDMConfig
from .context import MapLayer, ScoringContext, StateIndex

# --------------------------------------------------------------------------------------------------
# boxes
# --------------------------------------------------------------------------------------------------


def _translate_lon_lat(center: np.ndarray, heading: np.ndarray, lon: float | np.ndarray,
                       lat: float | np.ndarray) -> np.ndarray:
    """center + lon along heading + lat across it (nuPlan translate_longitudinally_and_laterally)."""
    half_pi = np.pi / 2.0
    dx = lat * np.cos(heading + half_pi) + lon * np.cos(heading)
    dy = lat * np.sin(heading + half_pi) + lon * np.sin(heading)
    return center + np.stack([dx, dy], axis=-1)


def ego_coords(states: np.ndarray, config: PDMConfig) -> np.ndarray:
    """Ego box corners and centre (spec 1.4): FL, RL, RR, FR, CENTER.

    Args:
        states: (..., 11) rear-axle states.
        config: version config (vehicle).
    Returns:
        (..., 5, 2) coordinates.
    """
    veh = config.vehicle
    h = states[..., StateIndex.HEADING]
    center = states[..., :2] + np.stack([veh.rear_axle_to_center_m * np.cos(h),
                                         veh.rear_axle_to_center_m * np.sin(h)], axis=-1)
    hl, hw = veh.half_length_m, veh.half_width_m
    return np.stack([
        _translate_lon_lat(center, h, hl, hw),
        _translate_lon_lat(center, h, -hl, hw),
        _translate_lon_lat(center, h, -hl, -hw),
        _translate_lon_lat(center, h, hl, -hw),
        center,
    ], axis=-2)


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of centred boxes, nuPlan OrientedBox order FL, RL, RR, FR.

    Args:
        boxes: (..., 5) (x, y, heading, length, width).
    Returns:
        (..., 4, 2) corners.
    """
    c = boxes[..., :2]
    h = boxes[..., 2]
    hl, hw = boxes[..., 3] / 2.0, boxes[..., 4] / 2.0
    return np.stack([
        _translate_lon_lat(c, h, hl, hw),
        _translate_lon_lat(c, h, -hl, hw),
        _translate_lon_lat(c, h, -hl, -hw),
        _translate_lon_lat(c, h, hl, -hw),
    ], axis=-2)


def polygons_from_corners(corners: np.ndarray) -> np.ndarray:
    """shapely Polygons with ring corner0 -> corner1 -> corner2 -> corner3 -> corner0.

    Args:
        corners: (N, 4, 2).
    Returns:
        (N,) polygons.
    """
    ring = np.concatenate([corners, corners[:, :1]], axis=1)
    return shapely.polygons(ring)


# --------------------------------------------------------------------------------------------------
# scene structures (derived once per context, cached weakly)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Observation:
    """Objects per 10 Hz step as seen by the scorer (struct of arrays).

    Attributes (M object instances, U tracks, R red-light instances):
        num_steps: number of observation steps.
        obj_step (M,), obj_track (M,), obj_corners (M, 4, 2), obj_polygons (M,), obj_bounds (M, 4).
        track_is_agent (U,), track_speed (U,) speed at first appearance, track_skip (U,) token contains
        "red_light" (skipped by NC and TTC), track_red_prefix (U,) token starts with "red_light" (TLC).
        red_step (R,), red_polygons (R,), red_bounds (R, 4).
    """

    num_steps: int
    obj_step: np.ndarray
    obj_track: np.ndarray
    obj_corners: np.ndarray
    obj_polygons: np.ndarray
    obj_bounds: np.ndarray
    track_is_agent: np.ndarray
    track_speed: np.ndarray
    track_skip: np.ndarray
    track_red_prefix: np.ndarray
    red_step: np.ndarray
    red_polygons: np.ndarray
    red_bounds: np.ndarray


def _bounds_of_corners(corners: np.ndarray) -> np.ndarray:
    """(N, c, 2) -> (N, 4) xmin, ymin, xmax, ymax."""
    return np.concatenate([corners.min(axis=-2), corners.max(axis=-2)], axis=-1)


def build_observation(
    num_steps: int,
    obj_step: np.ndarray,
    obj_track: np.ndarray,
    obj_box: np.ndarray,
    track_tokens: np.ndarray,
    track_is_agent: np.ndarray,
    track_velocity: np.ndarray,
    red_step: np.ndarray,
    red_polygons: np.ndarray,
    config: PDMConfig,
) -> Observation:
    """Assemble an Observation from per-instance boxes and per-track attributes.

    Args:
        num_steps: observation steps.
        obj_step (M,), obj_track (M,), obj_box (M, 5): instances.
        track_tokens (U,), track_is_agent (U,), track_velocity (U, 2): per track, at first appearance.
        red_step (R,), red_polygons (R,): red-light lane connectors per step.
        config: version config.
    Returns:
        Observation.
    """
    obj_box = np.asarray(obj_box, dtype=np.float64).reshape(-1, 5)
    corners = box_corners(obj_box)
    tokens = np.asarray(track_tokens).astype(str)
    red_polygons = np.asarray(red_polygons, dtype=object).reshape(-1)
    red_bounds = shapely.bounds(red_polygons) if len(red_polygons) else np.zeros((0, 4))
    vel = np.asarray(track_velocity, dtype=np.float64).reshape(-1, 2)
    return Observation(
        num_steps=int(num_steps),
        obj_step=np.asarray(obj_step, dtype=np.int64).reshape(-1),
        obj_track=np.asarray(obj_track, dtype=np.int64).reshape(-1),
        obj_corners=corners,
        obj_polygons=polygons_from_corners(corners) if len(corners) else np.zeros(0, dtype=object),
        obj_bounds=_bounds_of_corners(corners) if len(corners) else np.zeros((0, 4)),
        track_is_agent=np.asarray(track_is_agent, dtype=bool).reshape(-1),
        track_speed=np.hypot(vel[:, 0], vel[:, 1]),
        track_skip=np.char.find(tokens, config.red_light_token) >= 0 if len(tokens) else np.zeros(0, bool),
        track_red_prefix=np.char.startswith(tokens, config.red_light_token) if len(tokens) else np.zeros(0, bool),
        red_step=np.asarray(red_step, dtype=np.int64).reshape(-1),
        red_polygons=red_polygons,
        red_bounds=red_bounds,
    )


def observation_from_context(context: ScoringContext, config: PDMConfig,
                             remove_initial_overlaps: bool | None = None) -> Observation:
    """The scoring observation of a context (v2: log replay with t0-overlap removal, spec 2.1).

    Args:
        context: scene context.
        config: version config.
        remove_initial_overlaps: remove every track whose t=0 box intersects the initial ego footprint
            (default: config.remove_initial_overlaps, i.e. v2 True, v1 False).
    Returns:
        Observation.
    """
    remove = config.remove_initial_overlaps if remove_initial_overlaps is None else remove_initial_overlaps
    keep = np.ones(len(context.obj_step), dtype=bool)
    if remove and len(context.obj_step):
        first = np.nonzero(np.asarray(context.obj_step) == 0)[0]
        if len(first):
            ego_corners = ego_coords(np.asarray(context.initial_state)[None], config)[0, :4]
            ego_poly = polygons_from_corners(ego_corners[None])[0]
            obj_polys = polygons_from_corners(box_corners(np.asarray(context.obj_box)[first]))
            hit = shapely.intersects(ego_poly, obj_polys)
            bad_tracks = np.unique(np.asarray(context.obj_track)[first][hit])
            keep = ~np.isin(np.asarray(context.obj_track), bad_tracks)
    nsteps = min(int(context.num_obs_steps), config.num_obs_steps) if context.num_obs_steps else config.num_obs_steps
    return build_observation(
        nsteps,
        np.asarray(context.obj_step)[keep],
        np.asarray(context.obj_track)[keep],
        np.asarray(context.obj_box)[keep],
        context.track_tokens,
        context.track_is_agent,
        context.track_velocity,
        context.red_step if config.has_traffic_lights else np.zeros(0, np.int64),
        context.red_polygons if config.has_traffic_lights else np.zeros(0, dtype=object),
        config,
    )


@dataclass(frozen=True, eq=False)
class MapIndex:
    """Drivable-area map prepared for point queries.

    Attributes (D polygons):
        polygons (D,) prepared shapely polygons; bounds (D, 4);
        is_drivable (D,) ROADBLOCK / INTERSECTION / DRIVABLE_AREA / CARPARK_AREA;
        is_lane (D,) LANE / LANE_CONNECTOR; is_route (D,) lane with token in route_lane_ids;
        is_intersection (D,); centerline: prepared LineString.
    """

    polygons: np.ndarray
    bounds: np.ndarray
    is_drivable: np.ndarray
    is_lane: np.ndarray
    is_route: np.ndarray
    is_intersection: np.ndarray
    centerline: shapely.LineString


def build_map_index(map_polygons: np.ndarray, map_types: np.ndarray, map_tokens: np.ndarray,
                    route_lane_ids, centerline: np.ndarray) -> MapIndex:
    """Prepare the drivable map and the centerline for queries.

    Args:
        map_polygons (D,), map_types (D,) MapLayer codes, map_tokens (D,), route_lane_ids: ids;
        centerline: (C, 2+) polyline vertices.
    Returns:
        MapIndex.
    """
    polys = np.asarray(map_polygons, dtype=object).reshape(-1)
    types = np.asarray(map_types, dtype=np.int64).reshape(-1)
    tokens = np.asarray(map_tokens).astype(str).reshape(-1)
    if len(polys):
        shapely.prepare(polys)
    route = set(str(r) for r in route_lane_ids)
    is_lane = np.isin(types, [MapLayer.LANE, MapLayer.LANE_CONNECTOR])
    line = shapely.linestrings(np.asarray(centerline, dtype=np.float64)[:, :2])
    shapely.prepare(line)
    return MapIndex(
        polygons=polys,
        bounds=shapely.bounds(polys) if len(polys) else np.zeros((0, 4)),
        is_drivable=np.isin(types, [MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.DRIVABLE_AREA,
                                    MapLayer.CARPARK_AREA]),
        is_lane=is_lane,
        is_route=is_lane & np.array([t in route for t in tokens], dtype=bool),
        is_intersection=types == MapLayer.INTERSECTION,
        centerline=line,
    )


_MAP_CACHE: "weakref.WeakKeyDictionary[ScoringContext, MapIndex]" = weakref.WeakKeyDictionary()


def map_index_of(context: ScoringContext) -> MapIndex:
    """The (cached) MapIndex of a context."""
    idx = _MAP_CACHE.get(context)
    if idx is None:
        idx = build_map_index(context.map_polygons, context.map_types, context.map_tokens,
                              context.route_lane_ids, context.centerline)
        _MAP_CACHE[context] = idx
    return idx


# --------------------------------------------------------------------------------------------------
# point-in-polygon (strict interior: shapely contains_xy / STRtree 'within' semantics)
# --------------------------------------------------------------------------------------------------


def points_in_polygons(xy: np.ndarray, polygons: np.ndarray, bounds: np.ndarray,
                       poly_mask: np.ndarray, order: np.ndarray | None = None,
                       any_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """All (point, polygon) pairs with the point strictly inside the polygon.

    Args:
        xy: (N, 2) points.
        polygons: (D,) prepared polygons; bounds: (D, 4).
        poly_mask: (D,) which polygons to test.
        order: (N,) argsort of xy[:, 0] if already known (reused across layers).
        any_only: only "inside some polygon" matters: a point found inside one polygon is not tested
            against the others (each point is then reported once).
    Returns:
        point indices (P,), polygon indices (P,).
    """
    pts_out, poly_out = [], []
    if order is None:
        order = np.argsort(xy[:, 0], kind="stable")
    xs = xy[order, 0]
    ys = xy[order, 1]
    done = np.zeros(len(xs), dtype=bool) if any_only else None
    for d in np.nonzero(poly_mask)[0]:
        b = bounds[d]
        i0, i1 = np.searchsorted(xs, b[0], side="left"), np.searchsorted(xs, b[2], side="right")
        if i0 == i1:
            continue
        yy = ys[i0:i1]
        keep = (yy >= b[1]) & (yy <= b[3])
        if done is not None:
            keep &= ~done[i0:i1]
        sub = np.nonzero(keep)[0]
        if len(sub) == 0:
            continue
        inside = shapely.contains_xy(polygons[d], xs[i0:i1][sub], yy[sub])
        if done is not None:
            done[i0 + sub[inside]] = True
        sel = order[i0 + sub[inside]]
        pts_out.append(sel)
        poly_out.append(np.full(len(sel), d, dtype=np.int64))
    if not pts_out:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(pts_out), np.concatenate(poly_out)


def points_in_layer(xy: np.ndarray, map_index: MapIndex, layer_mask: np.ndarray,
                    order: np.ndarray | None = None) -> np.ndarray:
    """Whether each point is strictly inside any polygon of a layer (`is_in_layer`).

    Args:
        xy: (N, 2); layer_mask: (D,) polygons of the layer.
    Returns:
        (N,) bool.
    """
    out = np.zeros(len(xy), dtype=bool)
    if len(xy) == 0:
        return out
    pi, _ = points_in_polygons(xy, map_index.polygons, map_index.bounds, layer_mask, order, any_only=True)
    out[pi] = True
    return out


@dataclass(frozen=True)
class EgoAreas:
    """Per-step ego area flags (spec 2.4), each (K, T) bool; plus the centre-in-intersection flag."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    center_in_intersection: np.ndarray


def ego_areas(coords: np.ndarray, map_index: MapIndex) -> EgoAreas:
    """Ego area flags from corner / centre containment (PDMScorer._calculate_ego_area).

    Args:
        coords: (K, T, 5, 2) ego corners + centre.
        map_index: prepared map.
    Returns:
        EgoAreas of (K, T) flags.
    """
    k, t = coords.shape[:2]
    n_pose = k * t
    corners = coords[:, :, :4].reshape(-1, 2)  # (K*T*4, 2); point p -> pose p // 4
    centers = coords[:, :, 4].reshape(-1, 2)
    d = len(map_index.polygons)
    # corners in drivable polygons: a corner counts if inside any
    corner_order = np.argsort(corners[:, 0], kind="stable")
    center_order = np.argsort(centers[:, 0], kind="stable")
    pi, _ = points_in_polygons(corners, map_index.polygons, map_index.bounds, map_index.is_drivable, corner_order,
                               any_only=True)
    corner_in = np.zeros(len(corners), dtype=bool)
    corner_in[pi] = True
    non_drivable = ~corner_in.reshape(k, t, 4).all(axis=-1)
    # corners in lane polygons: per (pose, polygon) corner counts
    pi, di = points_in_polygons(corners, map_index.polygons, map_index.bounds, map_index.is_lane, corner_order)
    if len(pi):
        key = (pi // 4) * d + di
        uk, counts = np.unique(key, return_counts=True)
        pose = uk // d
        n_polys = np.bincount(pose, minlength=n_pose)
        all4 = np.zeros(n_pose, dtype=bool)
        all4[pose[counts == 4]] = True
        multiple = (n_polys > 1) & ~all4
    else:
        multiple = np.zeros(n_pose, dtype=bool)
    on_route = points_in_layer(centers, map_index, map_index.is_route, center_order)
    in_inter = points_in_layer(centers, map_index, map_index.is_intersection, center_order)
    return EgoAreas(
        multiple_lanes=multiple.reshape(k, t),
        non_drivable=non_drivable,
        oncoming=~on_route.reshape(k, t),
        center_in_intersection=in_inter.reshape(k, t),
    )


# --------------------------------------------------------------------------------------------------
# box-vs-object intersections
# --------------------------------------------------------------------------------------------------


def intersecting_pairs(box_coords: np.ndarray, box_steps: np.ndarray, inst_step: np.ndarray,
                       inst_bounds: np.ndarray, inst_polygons: np.ndarray,
                       num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """All (box, instance) pairs at the same step whose polygons intersect (shapely `intersects`).

    A bounding-box overlap test per step (touching boxes kept) selects the candidates; shapely decides.

    Args:
        box_coords: (E, 4, 2) query box corners (ring order FL, RL, RR, FR).
        box_steps: (E,) observation step of each box.
        inst_step (M,), inst_bounds (M, 4), inst_polygons (M,): instances.
        num_steps: observation steps.
    Returns:
        box indices (P,), instance indices (P,).
    """
    empty = np.zeros(0, np.int64)
    if len(inst_step) == 0 or len(box_coords) == 0:
        return empty, empty
    bb = _bounds_of_corners(box_coords)  # (E, 4)
    box_order = np.argsort(box_steps, kind="stable")
    box_cuts = np.searchsorted(box_steps[box_order], np.arange(num_steps + 1))
    inst_order = np.argsort(inst_step, kind="stable")
    inst_cuts = np.searchsorted(inst_step[inst_order], np.arange(num_steps + 1))
    es, ms = [], []
    for s in range(num_steps):
        b0, b1 = box_cuts[s], box_cuts[s + 1]
        i0, i1 = inst_cuts[s], inst_cuts[s + 1]
        if b0 == b1 or i0 == i1:
            continue
        bi = box_order[b0:b1]
        ii = inst_order[i0:i1]
        b = bb[bi]
        ib = inst_bounds[ii]
        hit = ((ib[None, :, 0] <= b[:, None, 2]) & (ib[None, :, 2] >= b[:, None, 0])
               & (ib[None, :, 1] <= b[:, None, 3]) & (ib[None, :, 3] >= b[:, None, 1]))
        r, c = np.nonzero(hit)
        if len(r):
            es.append(bi[r])
            ms.append(ii[c])
    if not es:
        return empty, empty
    e = np.concatenate(es)
    inst = np.concatenate(ms)
    ue, inv = np.unique(e, return_inverse=True)
    polys = polygons_from_corners(box_coords[ue])
    exact = shapely.intersects(polys[inv], inst_polygons[inst])
    return e[exact], inst[exact]


# tolerance (m) of the separating-axis decision; pairs closer than this to touching go to shapely
_SAT_EPS_M = 1e-6


def rectangles_intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether pairs of rectangles intersect (closed sets: touching counts), as shapely `intersects`.

    Separating-axis test on the 4 edge normals, in coordinates relative to the first corner of `a`.
    Pairs whose separation or penetration is within _SAT_EPS_M on the deciding axis (and degenerate
    boxes) are decided by shapely on the original coordinates, so the result equals shapely's.

    Args:
        a: (P, 4, 2) corners of rectangles (ring order, e.g. FL, RL, RR, FR).
        b: (P, 4, 2) corners of the other rectangles.
    Returns:
        (P,) bool.
    """
    p = len(a)
    if p == 0:
        return np.zeros(0, dtype=bool)
    origin = a[:, :1, :]
    ra = a - origin
    rb = b - origin
    axes = np.stack([ra[:, 1] - ra[:, 0], ra[:, 2] - ra[:, 1], rb[:, 1] - rb[:, 0], rb[:, 2] - rb[:, 1]], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        axes = axes / np.sqrt(axes[..., 0] ** 2 + axes[..., 1] ** 2)[..., None]  # (P, 4, 2)
        ax, ay = axes[:, :, None, 0], axes[:, :, None, 1]
        pa = ra[:, None, :, 0] * ax + ra[:, None, :, 1] * ay  # (P, 4 axes, 4 corners)
        pb = rb[:, None, :, 0] * ax + rb[:, None, :, 1] * ay
        gap = np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1))  # (P, 4) > 0: separated
        separated = (gap > _SAT_EPS_M).any(-1)
        overlapping = (gap < -_SAT_EPS_M).all(-1)
    out = overlapping & ~separated
    unsure = ~separated & ~overlapping
    if unsure.any():
        idx = np.nonzero(unsure)[0]
        out[idx] = shapely.intersects(polygons_from_corners(a[idx]), polygons_from_corners(b[idx]))
    return out


def _step_blocks(obs: "Observation") -> tuple[np.ndarray, np.ndarray]:
    """Instances grouped by observation step (cached on the Observation): order (M,), cuts (num_steps + 1,)."""
    cached = obs.__dict__.get("_step_blocks")
    if cached is None:
        order = np.argsort(obs.obj_step, kind="stable")
        cuts = np.searchsorted(obs.obj_step[order], np.arange(obs.num_steps + 1))
        cached = (order, cuts)
        object.__setattr__(obs, "_step_blocks", cached)
    return cached


def dense_box_hits(corners: np.ndarray, valid: np.ndarray, offsets: np.ndarray,
                   obs: "Observation") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All (candidate, step, offset, instance) with the query box intersecting the object at step t + offset.

    Filters: the bounding box of each (candidate, observation step)'s query boxes vs the instance boxes
    of that step, then per-pair bounding boxes, then `rectangles_intersect` (exact, shapely semantics).

    Args:
        corners: (K, T, F, 4, 2) query box corners (ego boxes, F offsets).
        valid: (K, T, F) which query boxes take part.
        offsets: (F,) observation-step offset of each slot (box (k, t, f) meets objects at step t + offsets[f]).
        obs: Observation (rectangular objects).
    Returns:
        k (P,), t (P,), f (P,), instance index (P,) of the intersecting pairs (unordered).
    """
    empty = np.zeros(0, np.int64)
    k_n, t_n, f_n = valid.shape
    if len(obs.obj_step) == 0 or not valid.any():
        return empty, empty, empty, empty
    c0, c1, c2, c3 = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :], corners[..., 3, :]
    lo = np.minimum(np.minimum(c0, c1), np.minimum(c2, c3))  # (K, T, F, 2)
    hi = np.maximum(np.maximum(c0, c1), np.maximum(c2, c3))
    # per (candidate, observation step): bounding box of the query boxes that meet that step
    n_s = int(obs.num_steps)
    step_lo = np.full((k_n, n_s, 2), np.inf)
    step_hi = np.full((k_n, n_s, 2), -np.inf)
    vm = valid[..., None]
    for f in range(f_n):
        off = int(offsets[f])
        n = min(t_n, n_s - off)
        if n <= 0:
            continue
        sl = slice(off, off + n)
        step_lo[:, sl] = np.minimum(step_lo[:, sl], np.where(vm[:, :n, f], lo[:, :n, f], np.inf))
        step_hi[:, sl] = np.maximum(step_hi[:, sl], np.where(vm[:, :n, f], hi[:, :n, f], -np.inf))
    ob = obs.obj_bounds
    os_ = obs.obj_step
    order, cuts = _step_blocks(obs)
    ks, ms = [], []
    for st in range(n_s):
        i0, i1 = cuts[st], cuts[st + 1]
        if i0 == i1:
            continue
        blk = order[i0:i1]
        b = ob[blk]  # (M_s, 4)
        lo_s, hi_s = step_lo[:, st], step_hi[:, st]  # (K, 2)
        near = ((b[None, :, 0] <= hi_s[:, None, 0]) & (b[None, :, 2] >= lo_s[:, None, 0])
                & (b[None, :, 1] <= hi_s[:, None, 1]) & (b[None, :, 3] >= lo_s[:, None, 1]))  # (K, M_s)
        r, c = np.nonzero(near)
        if len(r):
            ks.append(r)
            ms.append(blk[c])
    if not ks:
        return empty, empty, empty, empty
    kk, mm = np.concatenate(ks), np.concatenate(ms)
    # expand over the F slots: t = step(m) - offset(f)
    if f_n > 1:
        kk = np.repeat(kk, f_n)
        mm = np.repeat(mm, f_n)
        ff = np.tile(np.arange(f_n), len(kk) // f_n)
    else:
        ff = np.zeros(len(kk), np.int64)
    tt = os_[mm] - offsets[ff]
    ok = (tt >= 0) & (tt < t_n)
    kk, mm, ff, tt = kk[ok], mm[ok], ff[ok], tt[ok]
    ok = valid[kk, tt, ff]
    kk, mm, ff, tt = kk[ok], mm[ok], ff[ok], tt[ok]
    if len(kk) == 0:
        return empty, empty, empty, empty
    blo, bhi = lo[kk, tt, ff], hi[kk, tt, ff]
    ibx = ob[mm]
    ok = (ibx[:, 0] <= bhi[:, 0]) & (ibx[:, 2] >= blo[:, 0]) & (ibx[:, 1] <= bhi[:, 1]) & (ibx[:, 3] >= blo[:, 1])
    kk, mm, ff, tt = kk[ok], mm[ok], ff[ok], tt[ok]
    hit = rectangles_intersect(corners[kk, tt, ff], obs.obj_corners[mm])
    return kk[hit], tt[hit], ff[hit], mm[hit]


def _relative_angle(ego_xy: np.ndarray, ego_heading: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """arccos of the angle between the ego heading and ego -> target (nuPlan get_agent_relative_angle).

    NaN where the target coincides with the ego point (then neither ahead nor behind), as upstream.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = target_xy - ego_xy
        norm = np.sqrt(vec[..., 0] ** 2 + vec[..., 1] ** 2)
        unit = vec / norm[..., None]
        dot = np.cos(ego_heading) * unit[..., 0] + np.sin(ego_heading) * unit[..., 1]
        return np.arccos(dot)


def _first_per_group(group: np.ndarray, *order_keys: np.ndarray) -> np.ndarray:
    """Indices of the first element (lexicographic by order_keys) of each group."""
    if len(group) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort(tuple(reversed(order_keys)) + (group,))
    g = group[order]
    first = np.concatenate([[True], g[1:] != g[:-1]])
    return order[first]


# --------------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------------


def no_at_fault_collisions(states: np.ndarray, coords: np.ndarray, areas: EgoAreas,
                           obs: Observation, config: PDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """NC (spec 3.1) and the (K,) TLC-by-track-token flag (tracks whose token starts with "red_light").

    Args:
        states: (K, T, 11); coords: (K, T, 5, 2); areas: EgoAreas; obs: Observation; config.
    Returns:
        nc (K,) in {0, 0.5, 1}; red_prefix_hit (K,) bool.
    """
    k, t = states.shape[:2]
    valid = np.broadcast_to((np.arange(t) < obs.num_steps)[None, :, None], (k, t, 1))
    kk, tt, _, m = dense_box_hits(coords[:, :, None, :4], valid, np.zeros(1, np.int64), obs)
    nc = np.ones(k, dtype=np.float64)
    red_hit = np.zeros(k, dtype=bool)
    if len(kk) == 0:
        return nc, red_hit
    e = kk * t + tt
    u = obs.obj_track[m]
    red_hit[kk[obs.track_red_prefix[u]]] = True
    keep = ~obs.track_skip[u]
    e, m, u, kk, tt = e[keep], m[keep], u[keep], kk[keep], tt[keep]
    if len(e) == 0:
        return nc, red_hit
    first = _first_per_group(kk * (len(obs.track_speed) + 1) + u, tt)
    e, m, u, kk, tt = e[first], m[first], u[first], kk[first], tt[first]
    st = states[kk, tt]
    ego_speed = np.hypot(st[:, StateIndex.VELOCITY_X], st[:, StateIndex.VELOCITY_Y])
    stopped_ego = ego_speed <= config.collision_stopped_speed_mps
    stopped_track = ~obs.track_is_agent[u] | (obs.track_speed[u] <= config.collision_stopped_speed_mps)
    centroid = shapely.get_coordinates(shapely.centroid(obs.obj_polygons[m]))
    rel = _relative_angle(st[:, :2], st[:, StateIndex.HEADING], centroid)
    behind = rel > np.deg2rad(config.agent_behind_angle_deg)
    bumper = shapely.linestrings(np.stack([coords[kk, tt, 0], coords[kk, tt, 3]], axis=1))
    front = shapely.intersects(bumper, obs.obj_polygons[m])
    lateral_fault = areas.multiple_lanes[kk, tt] | areas.non_drivable[kk, tt]
    at_fault = ~stopped_ego & (stopped_track | (~behind & (front | lateral_fault)))
    value = np.where(obs.track_is_agent[u], 0.0, 0.5)
    np.minimum.at(nc, kk[at_fault], value[at_fault])
    return nc, red_hit


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC (spec 3.2): 0 if any step has a corner off the drivable area. Returns (K,)."""
    return np.where(areas.non_drivable.any(axis=-1), 0.0, 1.0)


def driving_direction_compliance(coords: np.ndarray, areas: EgoAreas, config: PDMConfig) -> np.ndarray:
    """DDC (spec 3.3): max over 11-sample windows of the oncoming progress; v2 exempts intersections.

    Args:
        coords: (K, T, 5, 2); areas: EgoAreas; config.
    Returns:
        (K,) in {0, 0.5, 1}.
    """
    center = coords[:, :, 4]
    step = np.zeros(center.shape[:2])
    step[:, 1:] = np.linalg.norm(center[:, 1:] - center[:, :-1], axis=-1)
    mask = areas.oncoming
    if config.ddc_intersection_exemption:
        mask = mask & ~areas.center_in_intersection
    step = np.where(mask, step, 0.0)
    horizon = int(config.driving_direction_horizon_s / config.dt_s)
    windows = np.stack([step[:, max(0, i - horizon):i + 1].sum(axis=-1) for i in range(step.shape[1])], axis=-1)
    worst = windows.max(axis=-1)
    return np.where(worst < config.driving_direction_compliance_threshold_m, 1.0,
                    np.where(worst < config.driving_direction_violation_threshold_m, 0.5, 0.0))


def traffic_light_compliance(coords: np.ndarray, obs: Observation, red_prefix_hit: np.ndarray) -> np.ndarray:
    """TLC (spec 3.4): 0 if the ego polygon intersects a red-light polygon at any step. Returns (K,)."""
    k, t = coords.shape[:2]
    tlc = np.where(red_prefix_hit, 0.0, 1.0)
    if len(obs.red_step) == 0:
        return tlc
    steps = np.broadcast_to(np.arange(t), (k, t)).reshape(-1)
    e, _ = intersecting_pairs(coords[:, :, :4].reshape(-1, 4, 2), steps, obs.red_step, obs.red_bounds,
                              obs.red_polygons, max(obs.num_steps, t, int(obs.red_step.max()) + 1))
    tlc[e // t] = 0.0
    return tlc


def raw_progress(coords: np.ndarray, map_index: MapIndex) -> np.ndarray:
    """Raw EP (spec 3.5): max(0, arc length of the end centre - of the start centre) on the centerline.

    Args:
        coords: (K, T, 5, 2).
    Returns:
        (K,) metres.
    """
    # the start centres are usually one point (all proposals start from the initial state): project once
    start, inv = np.unique(coords[:, 0, 4], axis=0, return_inverse=True)
    with np.errstate(invalid="ignore"):
        s0 = shapely.line_locate_point(map_index.centerline, shapely.points(start))[inv.reshape(-1)]
        s1 = shapely.line_locate_point(map_index.centerline, shapely.points(coords[:, -1, 4]))
    return np.clip(s1 - s0, 0.0, None)


def time_to_collision(states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation,
                      map_index: MapIndex, config: PDMConfig) -> np.ndarray:
    """TTC within bound (spec 3.6), with its own ignore set and (t outer, offset inner) order.

    Args:
        states: (K, T, 11); coords: (K, T, 5, 2); areas; obs; map_index; config.
    Returns:
        (K,) in {0, 1}.
    """
    k, t = states.shape[:2]
    ttc = np.ones(k, dtype=np.float64)
    offsets = np.asarray(config.ttc_offsets_steps, dtype=np.int64)
    last = min(config.ttc_last_step, t - 1)
    n_t = last + 1
    speed = np.hypot(states[..., StateIndex.VELOCITY_X], states[..., StateIndex.VELOCITY_Y])  # (K, T)
    h = states[..., StateIndex.HEADING]
    dxy = np.stack([np.cos(h) * speed, np.sin(h) * speed], axis=-1)  # (K, T, 2)
    delta_t = offsets.astype(np.float64) * config.dt_s  # (F,)
    proj = coords[:, :n_t, None, :4] + dxy[:, :n_t, None, None, :] * delta_t[None, None, :, None, None]
    # (K, n_t, F, 4, 2); only boxes of moving ego are relevant (speed < threshold is skipped)
    moving = speed[:, :n_t] >= config.ttc_stopped_speed_mps  # (K, n_t)
    valid = moving[:, :, None] & ((np.arange(n_t)[:, None] + offsets[None, :]) < obs.num_steps)[None]
    pk, pt, pf, m = dense_box_hits(proj, valid, offsets, obs)
    if len(pk) == 0:
        return ttc
    u = obs.obj_track[m]
    keep = ~obs.track_skip[u]
    pk, pt, pf, m, u = pk[keep], pt[keep], pf[keep], m[keep], u[keep]
    if len(pk) == 0:
        return ttc
    first = _first_per_group(pk * (len(obs.track_speed) + 1) + u, pt, pf)
    pk, pt, m = pk[first], pt[first], m[first]
    st = states[pk, pt]
    centroid = shapely.get_coordinates(shapely.centroid(obs.obj_polygons[m]))
    rel = _relative_angle(st[:, :2], st[:, StateIndex.HEADING], centroid)
    ahead = rel < np.deg2rad(config.agent_ahead_angle_deg)
    behind = rel > np.deg2rad(config.agent_behind_angle_deg)
    area = areas.multiple_lanes[pk, pt] | areas.non_drivable[pk, pt]
    need = ~ahead & ~area & ~behind
    if need.any():
        area = area.copy()
        area[need] = points_in_layer(st[need, :2], map_index, map_index.is_intersection)
    danger = ahead | (area & ~behind)
    ttc[pk[danger]] = 0.0
    return ttc


def lane_keeping(coords: np.ndarray, areas: EgoAreas, map_index: MapIndex, config: PDMConfig) -> np.ndarray:
    """LK (spec 3.7): 0 if the centre is > 0.5 m from the centerline for 20 consecutive non-intersection steps.

    Args:
        coords: (K, T, 5, 2); areas; map_index; config.
    Returns:
        (K,) in {0, 1}.
    """
    k, t = coords.shape[:2]
    center = coords[:, :, 4].reshape(-1, 2)
    near = shapely.dwithin(map_index.centerline, shapely.points(center),
                           config.lane_keeping_deviation_limit_m).reshape(k, t)
    deviates = ~near
    need = int(np.ceil(config.lane_keeping_horizon_window_s / config.dt_s))
    run = np.zeros(k, dtype=np.int64)
    failed = np.zeros(k, dtype=bool)
    inter = areas.center_in_intersection
    for i in range(t):
        run = np.where(inter[:, i], run, np.where(deviates[:, i], run + 1, 0))
        failed |= run >= need
    return np.where(failed, 0.0, 1.0)
