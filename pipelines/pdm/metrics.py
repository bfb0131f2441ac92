"""NAVSIM's PDM sub-metrics as pure functions over arrays (candidates K x steps T).

Reproduces `PDMScorer` (navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py, v1 = tag
v1.1, v2 = main @ 0a380a9) and `get_collision_type` (pdm_scorer_utils.py), restated from
shared/spec/navsim-metrics.md sections 2.2-2.4 and 3.1-3.7:
- ego area flags (multiple lanes, non-drivable, oncoming) with strict point-in-polygon;
- NC with collision classification and the per-candidate ignore-set semantics, DAC, DDC, TLC,
  raw progress, TTC (its own ignore set, t outer / offset inner), LK.
The sequential ignore-set loops of upstream reduce to "the first (step[, offset]) at which a track
touches the ego decides": all intersecting (k, t, object) pairs are found at once (numpy bounding-box
prefilters, then an exact separating-axis rectangle test that hands near-touching pairs to shapely
`intersects`), sorted, and only each (candidate, track)'s first pair is classified. LK's distance to
the centerline is a grid-bucketed point-to-segment distance, shapely `dwithin` deciding points within
1e-7 m of the threshold. Every shortcut returns exactly what the shapely predicate would.
With `return_unstable`, a metric also returns (K,) bool: whether its outcome would change if a deciding
quantity moved by the tolerances of `PDMConfig.knife_edge` (the knife edges of `pipelines.pdm.unstable`).
Geometry: global frame, metres, radians. Returned scores are (K,) float64.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import shapely

from .config import PDMConfig
from . import unstable as unstable_mod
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
    c, s = np.cos(h), np.sin(h)
    c90, s90 = np.cos(h + np.pi / 2.0), np.sin(h + np.pi / 2.0)
    out = np.empty(h.shape + (5, 2))
    cx = states[..., 0] + veh.rear_axle_to_center_m * c
    cy = states[..., 1] + veh.rear_axle_to_center_m * s
    hl, hw = veh.half_length_m, veh.half_width_m
    # the arithmetic of _translate_lon_lat, with the trigonometry shared by the four corners
    for i, (lon, lat) in enumerate(((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))):
        out[..., i, 0] = cx + (lat * c90 + lon * c)
        out[..., i, 1] = cy + (lat * s90 + lon * s)
    out[..., 4, 0] = cx
    out[..., 4, 1] = cy
    return out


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
        corners: (..., 4, 2).
    Returns:
        (...,) polygons.
    """
    ring = np.concatenate([corners, corners[..., :1, :]], axis=-2)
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
# point-to-polyline distance threshold (exact: shapely dwithin decides the borderline points)
# --------------------------------------------------------------------------------------------------

# points whose float distance is within this of the threshold are decided by shapely
_DIST_EPS_M = 1e-7


@dataclass(frozen=True, eq=False)
class SegmentGrid:
    """Polyline segments bucketed on a uniform grid for "distance <= radius" queries.

    Every segment is registered in each cell its bounding box, grown by radius_m (+ a margin),
    overlaps; a point farther than radius_m from every segment of its cell is farther from the line.

    Attributes (S segments, nx * ny cells, E registrations):
        origin (2,) grid corner; cell_m; nx, ny; radius_m; starts (nx * ny + 1,) CSR offsets into
        seg (E,) segment indices; a (S, 2), b (S, 2) segment end points.
    """

    origin: np.ndarray
    cell_m: float
    nx: int
    ny: int
    radius_m: float
    starts: np.ndarray
    seg: np.ndarray
    a: np.ndarray
    b: np.ndarray


def build_segment_grid(vertices: np.ndarray, radius_m: float, cell_m: float = 1.0,
                       max_cells: int = 4_000_000) -> SegmentGrid:
    """Bucket the segments of a polyline (C, 2) for `points_near_polyline` with this radius."""
    v = np.asarray(vertices, dtype=np.float64)[:, :2]
    a, b = v[:-1], v[1:]
    grow = radius_m + 1e-3  # margin >> rounding of the cell arithmetic
    lo = np.minimum(a, b) - grow
    hi = np.maximum(a, b) + grow
    origin = lo.min(axis=0) if len(lo) else np.zeros(2)
    extent = (hi.max(axis=0) - origin) if len(hi) else np.ones(2)
    cell = float(cell_m)
    while (extent[0] / cell + 1) * (extent[1] / cell + 1) > max_cells:
        cell *= 2.0
    nx, ny = int(extent[0] // cell) + 1, int(extent[1] // cell) + 1
    i0 = np.floor((lo - origin) / cell).astype(np.int64)
    i1 = np.floor((hi - origin) / cell).astype(np.int64)
    i0 = np.clip(i0, 0, [nx - 1, ny - 1])
    i1 = np.clip(i1, 0, [nx - 1, ny - 1])
    wx, wy = i1[:, 0] - i0[:, 0] + 1, i1[:, 1] - i0[:, 1] + 1
    cnt = wx * wy
    seg = np.repeat(np.arange(len(a)), cnt)
    local = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    cx = i0[seg, 0] + local % wx[seg]
    cy = i0[seg, 1] + local // wx[seg]
    key = cy * nx + cx
    order = np.argsort(key, kind="stable")
    starts = np.searchsorted(key[order], np.arange(nx * ny + 1))
    return SegmentGrid(origin=origin, cell_m=cell, nx=nx, ny=ny, radius_m=float(radius_m), starts=starts,
                       seg=seg[order], a=a, b=b)


def points_near_polyline(xy: np.ndarray, line: shapely.LineString, grid: SegmentGrid,
                         edge_tol_m: float | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Whether each point is within grid.radius_m of the polyline (shapely `dwithin` semantics: <=).

    Point-to-segment distances over the segments of each point's grid cell; points within _DIST_EPS_M
    of the threshold are decided by shapely, so the result equals `shapely.dwithin(line, points, r)`.

    Args:
        xy: (N, 2) points.
        line: the polyline as a (prepared) LineString.
        grid: its SegmentGrid.
        edge_tol_m: also say which points lie within this of the radius (distance to the line in
            [r - tol, r + tol]): knife edges.
    Returns:
        (N,) bool; with edge_tol_m, (near (N,), knife_edge (N,)).
    """
    n = len(xy)
    out = np.zeros(n, dtype=bool)
    edge = np.zeros(n, dtype=bool)
    if n == 0 or len(grid.a) == 0:
        return out if edge_tol_m is None else (out, edge)
    cell = np.floor((xy - grid.origin) / grid.cell_m)
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < grid.nx) & (cell[:, 1] >= 0) & (cell[:, 1] < grid.ny)
    pts = np.nonzero(inside)[0]
    key = cell[pts, 1].astype(np.int64) * grid.nx + cell[pts, 0].astype(np.int64)
    s0 = grid.starts[key]
    cnt = grid.starts[key + 1] - s0
    has = cnt > 0
    pts, s0, cnt = pts[has], s0[has], cnt[has]
    if len(pts) == 0:
        return out if edge_tol_m is None else (out, edge)
    pi = np.repeat(pts, cnt)
    si = grid.seg[np.repeat(s0 - np.cumsum(cnt) + cnt, cnt) + np.arange(cnt.sum())]
    a, b, p = grid.a[si], grid.b[si], xy[pi]
    v = b - a
    w = p - a
    len2 = v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.where(len2 > 0.0, (w[:, 0] * v[:, 0] + w[:, 1] * v[:, 1]) / len2, 0.0)
    r = np.clip(r, 0.0, 1.0)
    dx = w[:, 0] - r * v[:, 0]
    dy = w[:, 1] - r * v[:, 1]
    d = np.sqrt(dx * dx + dy * dy)
    rad = grid.radius_m
    sure = np.zeros(n, dtype=bool)
    sure[pi[d < rad - _DIST_EPS_M]] = True
    close = np.zeros(n, dtype=bool)
    close[pi[np.abs(d - rad) <= _DIST_EPS_M]] = True
    unsure = close & ~sure
    out |= sure
    if unsure.any():
        idx = np.nonzero(unsure)[0]
        out[idx] = shapely.dwithin(line, shapely.points(xy[idx]), rad)
    if edge_tol_m is None:
        return out
    inner = np.zeros(n, dtype=bool)
    inner[pi[d < rad - edge_tol_m]] = True
    edge[pi[np.abs(d - rad) <= edge_tol_m]] = True
    return out, edge & ~inner


def centerline_grid(map_index: "MapIndex", radius_m: float) -> SegmentGrid:
    """The (cached) SegmentGrid of a MapIndex's centerline for a radius."""
    cache = map_index.__dict__.setdefault("_segment_grids", {})
    grid = cache.get(radius_m)
    if grid is None:
        grid = build_segment_grid(shapely.get_coordinates(map_index.centerline), radius_m)
        cache[radius_m] = grid
    return grid


# --------------------------------------------------------------------------------------------------
# point-in-polygon raster: cells surely inside / surely outside a polygon, the rest decided by shapely
# --------------------------------------------------------------------------------------------------

# a cell is "unsure" when some boundary point is within this distance (m, per axis) of it: far above the
# rounding of the cell arithmetic (~1e-9 m at UTM magnitudes), so a surely classified cell is exact
_PIP_MARGIN_M = 1e-5
_PIP_OUT, _PIP_IN, _PIP_UNSURE = 0, 1, 2


@dataclass(frozen=True, eq=False)
class PolygonRaster:
    """A uniform grid over a polygon's bounds, each cell surely outside, surely inside or unsure.

    Attributes (ny * nx cells, row-major from the lower-left corner):
        origin (2,) lower-left corner; cell_m; nx, ny; state (ny, nx) int8: _PIP_OUT, _PIP_IN or _PIP_UNSURE.
    """

    origin: np.ndarray
    cell_m: float
    nx: int
    ny: int
    state: np.ndarray


def build_polygon_raster(polygon, cell_m: float = 0.25, max_cells: int = 20_000) -> PolygonRaster | None:
    """Classify the cells of a grid over a (valid) polygon for `points_in_polygons`.

    Unsure cells are those within _PIP_MARGIN_M of a boundary edge (each edge is cut into pieces no
    longer than a cell, every cell a piece's margin-grown bounding box overlaps is unsure). Any other
    cell lies entirely in the interior or entirely in the exterior; which one is the parity of the
    boundary crossings of its row's centre line to the right of it (crossing number with the half-open
    rule; those crossings all lie in unsure cells, so the comparison is exact).

    Args:
        polygon: a shapely Polygon or MultiPolygon.
        cell_m: cell size (m), doubled until the grid has at most max_cells cells.
    Returns:
        PolygonRaster, or None for an empty, invalid or non-polygonal geometry (callers use shapely).
    """
    if shapely.is_empty(polygon) or shapely.get_type_id(polygon) not in (3, 6) or not shapely.is_valid(polygon):
        return None
    coords, ring = shapely.get_coordinates(shapely.get_rings(shapely.get_parts(polygon)), return_index=True)
    same = ring[:-1] == ring[1:]
    a, b = coords[:-1][same], coords[1:][same]
    m = _PIP_MARGIN_M
    lo_b, hi_b = coords.min(axis=0), coords.max(axis=0)
    if not (np.isfinite(lo_b).all() and np.isfinite(hi_b).all()) or np.abs(coords).max() > 1e8:
        return None
    cell = float(cell_m)
    origin = lo_b - 2 * m
    extent = hi_b + 2 * m - origin
    while (extent[0] / cell + 1) * (extent[1] / cell + 1) > max_cells:
        cell *= 2.0
    nx, ny = int(extent[0] // cell) + 1, int(extent[1] // cell) + 1
    a0, b0 = a - origin, b - origin  # local coordinates
    # boundary pieces of length <= one cell
    d = b0 - a0
    n_piece = np.maximum(np.ceil(np.hypot(d[:, 0], d[:, 1]) / cell), 1).astype(np.int64)
    e = np.repeat(np.arange(len(a0)), n_piece)
    k = np.arange(n_piece.sum()) - np.repeat(np.cumsum(n_piece) - n_piece, n_piece)
    t0 = (k / n_piece[e])[:, None]
    t1 = ((k + 1) / n_piece[e])[:, None]
    p0 = a0[e] + t0 * d[e]
    p1 = a0[e] + t1 * d[e]
    lim = np.array([nx - 1, ny - 1])
    i0 = np.minimum(np.maximum(np.floor((np.minimum(p0, p1) - m) / cell).astype(np.int64), 0), lim)
    i1 = np.minimum(np.maximum(np.floor((np.maximum(p0, p1) + m) / cell).astype(np.int64), 0), lim)
    # every cell of each piece's grown box (at most 3 x 3 cells: a piece is no longer than a cell)
    w = i1 - i0
    span = w.max(axis=0) + 1
    ox, oy = np.meshgrid(np.arange(span[0]), np.arange(span[1]))
    ox, oy = ox.reshape(1, -1), oy.reshape(1, -1)
    ok = (ox <= w[:, :1]) & (oy <= w[:, 1:])
    flat = (i0[:, 1:] + oy) * nx + (i0[:, :1] + ox)
    unsure = np.zeros(ny * nx, dtype=bool)
    unsure[flat[ok]] = True
    unsure = unsure.reshape(ny, nx)
    # crossings of the row centre lines y_j = (j + 0.5) * cell (half-open rule on the edge's y range)
    ylo, yhi = np.minimum(a0[:, 1], b0[:, 1]), np.maximum(a0[:, 1], b0[:, 1])
    j_lo = np.ceil(ylo / cell - 0.5).astype(np.int64)  # first row with y_j >= ylo (same map for a shared vertex)
    j_hi = np.ceil(yhi / cell - 0.5).astype(np.int64)
    j_lo, j_hi = np.minimum(np.maximum(j_lo, 0), ny), np.minimum(np.maximum(j_hi, 0), ny)
    cnt = np.maximum(j_hi - j_lo, 0)
    ce = np.repeat(np.arange(len(a0)), cnt)
    cj = np.repeat(j_lo, cnt) + np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    yc = (cj + 0.5) * cell
    dye = d[ce, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.minimum(np.maximum((yc - a0[ce, 1]) / dye, 0.0), 1.0)
    xc = a0[ce, 0] + t * d[ce, 0]
    col = np.minimum(np.maximum(np.floor(xc / cell).astype(np.int64), 0), nx - 1)
    # parity of the crossings strictly right of cell i (col > i): a reversed cumulative count per row
    hist = np.bincount(cj * nx + col, minlength=ny * nx).reshape(ny, nx) & 1
    parity = np.zeros((ny, nx), dtype=np.int8)
    parity[:, :-1] = np.bitwise_xor.accumulate(hist[:, :0:-1], axis=1)[:, ::-1]
    state = np.where(unsure, np.int8(_PIP_UNSURE), parity).astype(np.int8)
    return PolygonRaster(origin=origin, cell_m=cell, nx=nx, ny=ny, state=state)


def raster_state(raster: PolygonRaster, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cell state (_PIP_OUT / _PIP_IN / _PIP_UNSURE) of points (N,) x, y; points off the grid are outside."""
    cx = np.floor((x - raster.origin[0]) / raster.cell_m)
    cy = np.floor((y - raster.origin[1]) / raster.cell_m)
    on = (cx >= 0) & (cx < raster.nx) & (cy >= 0) & (cy < raster.ny)
    out = np.zeros(len(x), dtype=np.int8)
    out[on] = raster.state[cy[on].astype(np.int64), cx[on].astype(np.int64)]
    return out


# a raster is built (~1 ms) only where it pays off in one call: prepared shapely takes ~90 ns per point on a
# box and ~150-260 ns on polygons of 16-300 vertices, a raster lookup ~45 ns
_RASTER_MIN_POINTS = 5000
_RASTER_MIN_VERTICES = 9


def _raster_of(rasters: dict | None, polygons: np.ndarray, d: int, n_points: int) -> PolygonRaster | None:
    """The cached raster of polygon d, built on the first call with at least _RASTER_MIN_POINTS points
    (None, and shapely decides, for simple polygons of fewer than _RASTER_MIN_VERTICES vertices)."""
    if rasters is None:
        return None
    if d in rasters:
        return rasters[d]
    if n_points < _RASTER_MIN_POINTS:
        return None
    poly = polygons[d]
    rasters[d] = build_polygon_raster(poly) if shapely.get_num_coordinates(poly) >= _RASTER_MIN_VERTICES else None
    return rasters[d]


def strict_contains_xy(polygon, x: np.ndarray, y: np.ndarray, raster: PolygonRaster | None) -> np.ndarray:
    """shapely.contains_xy(polygon, x, y) (boundary = outside), with surely classified cells from a raster.

    Args:
        polygon: (prepared) shapely polygon; x, y: (N,) coordinates; raster: its PolygonRaster or None.
    Returns:
        (N,) bool, identical to shapely.contains_xy.
    """
    if raster is None:
        return shapely.contains_xy(polygon, x, y)
    st = raster_state(raster, x, y)
    inside = st == _PIP_IN
    unsure = np.nonzero(st == _PIP_UNSURE)[0]
    if len(unsure):
        inside[unsure] = shapely.contains_xy(polygon, x[unsure], y[unsure])
    return inside


def pip_rasters(map_index: "MapIndex") -> dict:
    """The (lazily filled) per-polygon raster cache of a MapIndex: {polygon index: PolygonRaster | None}."""
    return map_index.__dict__.setdefault("_pip_rasters", {})


# --------------------------------------------------------------------------------------------------
# point-in-polygon (strict interior: shapely contains_xy / STRtree 'within' semantics)
# --------------------------------------------------------------------------------------------------


def points_in_polygons(xy: np.ndarray, polygons: np.ndarray, bounds: np.ndarray,
                       poly_mask: np.ndarray, order: np.ndarray | None = None,
                       any_only: bool = False, rasters: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All (point, polygon) pairs with the point strictly inside the polygon.

    Args:
        xy: (N, 2) points.
        polygons: (D,) prepared polygons; bounds: (D, 4).
        poly_mask: (D,) which polygons to test.
        order: (N,) argsort of xy[:, 0] if already known (reused across layers).
        any_only: only "inside some polygon" matters: a point found inside one polygon is not tested
            against the others (each point is then reported once).
        rasters: a per-polygon PolygonRaster cache (`pip_rasters`), filled on demand; None: shapely only.
    Returns:
        point indices (P,), polygon indices (P,).
    """
    pts_out, poly_out = [], []
    if order is None:
        order = np.argsort(xy[:, 0])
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
        inside = strict_contains_xy(polygons[d], xs[i0:i1][sub], yy[sub], _raster_of(rasters, polygons, d, len(sub)))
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
    pi, _ = points_in_polygons(xy, map_index.polygons, map_index.bounds, layer_mask, order, any_only=True,
                               rasters=pip_rasters(map_index))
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
    corner_order = np.argsort(corners[:, 0])  # any order of equal keys gives the same pairs
    center_order = np.argsort(centers[:, 0])
    rasters = pip_rasters(map_index)
    pi, _ = points_in_polygons(corners, map_index.polygons, map_index.bounds, map_index.is_drivable, corner_order,
                               any_only=True, rasters=rasters)
    corner_in = np.zeros(len(corners), dtype=bool)
    corner_in[pi] = True
    non_drivable = ~corner_in.reshape(k, t, 4).all(axis=-1)
    # corners in lane polygons: per (pose, polygon) corner counts
    pi, di = points_in_polygons(corners, map_index.polygons, map_index.bounds, map_index.is_lane, corner_order,
                                rasters=rasters)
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


# tolerance (m) of the separating-axis decision; pairs closer than this to touching go to shapely
_SAT_EPS_M = 1e-6


def rectangles_intersect(a: np.ndarray, b: np.ndarray, edge_tol_m: float | None = None
                         ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Whether pairs of rectangles intersect (closed sets: touching counts), as shapely `intersects`.

    Separating-axis test on the 4 edge normals, in coordinates relative to the first corner of `a`.
    Pairs whose separation or penetration is within _SAT_EPS_M on the deciding axis (and degenerate
    boxes) are decided by shapely on the original coordinates, so the result equals shapely's.
    Computed on (corner, pair) planes so every operation runs over the P pairs at once.

    Args:
        a: (P, 4, 2) corners of rectangles (ring order, e.g. FL, RL, RR, FR).
        b: (P, 4, 2) corners of the other rectangles.
        edge_tol_m: also say which pairs are within this of touching (the largest separating-axis gap,
            positive apart, negative overlapping, within +-edge_tol_m): a knife edge.
    Returns:
        (P,) bool; with edge_tol_m, (intersects (P,), knife_edge (P,)).
    """
    p = len(a)
    if p == 0:
        return np.zeros(0, dtype=bool) if edge_tol_m is None else (np.zeros(0, bool), np.zeros(0, bool))
    at = np.ascontiguousarray(np.moveaxis(a, 0, -1))  # (4, 2, P)
    bt = np.ascontiguousarray(np.moveaxis(b, 0, -1))
    ox, oy = at[0, 0], at[0, 1]
    ax_ = at[:, 0] - ox  # (4, P) relative coordinates
    ay_ = at[:, 1] - oy
    bx_ = bt[:, 0] - ox
    by_ = bt[:, 1] - oy
    separated = np.zeros(p, dtype=bool)
    overlapping = np.ones(p, dtype=bool)
    max_gap = np.full(p, -np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        for xs, ys, i in ((ax_, ay_, 0), (ax_, ay_, 1), (bx_, by_, 0), (bx_, by_, 1)):
            nx = xs[i + 1] - xs[i]
            ny = ys[i + 1] - ys[i]
            norm = np.sqrt(nx * nx + ny * ny)
            nx = nx / norm
            ny = ny / norm
            pa = ax_ * nx + ay_ * ny  # (4, P)
            pb = bx_ * nx + by_ * ny
            gap = np.maximum(np.minimum(np.minimum(pb[0], pb[1]), np.minimum(pb[2], pb[3]))
                             - np.maximum(np.maximum(pa[0], pa[1]), np.maximum(pa[2], pa[3])),
                             np.minimum(np.minimum(pa[0], pa[1]), np.minimum(pa[2], pa[3]))
                             - np.maximum(np.maximum(pb[0], pb[1]), np.maximum(pb[2], pb[3])))
            separated |= gap > _SAT_EPS_M
            overlapping &= gap < -_SAT_EPS_M
            if edge_tol_m is not None:
                max_gap = np.maximum(max_gap, gap)
    out = overlapping & ~separated
    unsure = ~separated & ~overlapping
    if unsure.any():
        idx = np.nonzero(unsure)[0]
        out[idx] = shapely.intersects(polygons_from_corners(a[idx]), polygons_from_corners(b[idx]))
    if edge_tol_m is None:
        return out
    return out, np.abs(max_gap) <= edge_tol_m


def corner_bounds(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of boxes: (..., 4, 2) corners -> min (..., 2), max (..., 2)."""
    c0, c1, c2, c3 = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :], corners[..., 3, :]
    return (np.minimum(np.minimum(c0, c1), np.minimum(c2, c3)),
            np.maximum(np.maximum(c0, c1), np.maximum(c2, c3)))


def dense_box_hits(corners: np.ndarray, valid: np.ndarray, offsets: np.ndarray, obs: "Observation",
                   shift: np.ndarray | None = None, edge_tol_m: float | None = None) -> tuple[np.ndarray, ...]:
    """All (candidate, step, slot, instance) with the query box intersecting the object at step t + offset.

    Query box (k, t, f) = corners[k, t] + shift[k, t, f] (the ego box translated per slot; the translated
    boxes are only formed for the final pairs). Filters: the bounding box of all query boxes meeting an
    observation step vs each instance of that step, then the bounding box of each (candidate, observation
    step)'s query boxes vs the surviving instances (one (C, K) comparison), then per-pair bounding boxes,
    then `rectangles_intersect` (exact, shapely semantics). The bounds of a translated box are the
    translated bounds exactly (rounding is monotonic), so no filter drops a pair shapely would keep.

    Args:
        corners: (K, T, 4, 2) query box corners (ego boxes).
        valid: (K, T, F) which query boxes take part.
        offsets: (F,) observation-step offset of each slot (box (k, t, f) meets objects at step t + offsets[f]).
        obs: Observation (rectangular objects).
        shift: (K, T, F, 2) translation of each slot's box (None: F = 1, no translation).
        edge_tol_m: also return the pairs within this of touching (`rectangles_intersect`), hit or not.
    Returns:
        k (P,), t (P,), f (P,), instance index (P,) of the intersecting pairs (unordered); with edge_tol_m,
        the intersecting and the knife-edge pairs, and hit (P,), knife_edge (P,) after the indices.
    """
    empty = np.zeros(0, np.int64)
    k_n, t_n, f_n = valid.shape
    if len(obs.obj_step) == 0 or not valid.any():
        none = (empty, empty, empty, empty)
        return none if edge_tol_m is None else none + (np.zeros(0, bool), np.zeros(0, bool))
    base_lo, base_hi = corner_bounds(corners)  # (K, T, 2)
    if edge_tol_m is not None:  # bounding boxes grown so that near-touching pairs survive the prefilters
        base_lo, base_hi = base_lo - edge_tol_m, base_hi + edge_tol_m
    if shift is None:
        lo, hi = base_lo[:, :, None], base_hi[:, :, None]  # (K, T, 1, 2)
    else:
        lo, hi = base_lo[:, :, None] + shift, base_hi[:, :, None] + shift  # (K, T, F, 2)
    # per (candidate, observation step): bounding box of the query boxes that meet that step, as (S, K)
    n_s = int(obs.num_steps)
    step_b = np.empty((4, n_s, k_n))  # xmin, ymin, xmax, ymax
    step_b[:2] = np.inf
    step_b[2:] = -np.inf
    for f in range(f_n):
        off = int(offsets[f])
        n = min(t_n, n_s - off)
        if n <= 0:
            continue
        v = valid[:, :n, f].T  # (n, K)
        for j, (arr, fill, op) in enumerate(((lo, np.inf, np.minimum), (hi, -np.inf, np.maximum))):
            for a in range(2):
                tgt = step_b[2 * j + a, off:off + n]
                op(tgt, np.where(v, arr[:, :n, f, a].T, fill), out=tgt)
    ob = obs.obj_bounds
    os_ = obs.obj_step
    # instances near any query box of their step (union over candidates)
    cand = np.nonzero((os_ >= 0) & (os_ < n_s))[0]
    s_c = os_[cand]
    b = ob[cand]
    ok = ((b[:, 0] <= step_b[2].max(axis=1)[s_c]) & (b[:, 2] >= step_b[0].min(axis=1)[s_c])
          & (b[:, 1] <= step_b[3].max(axis=1)[s_c]) & (b[:, 3] >= step_b[1].min(axis=1)[s_c]))
    cand = cand[ok]
    none = (empty, empty, empty, empty) if edge_tol_m is None else (empty,) * 4 + (np.zeros(0, bool),) * 2
    if len(cand) == 0:
        return none
    s_c = os_[cand]
    b = ob[cand].T[..., None]  # (4, C, 1)
    near = b[0] <= step_b[2][s_c]  # (C, K): row gathers
    near &= b[2] >= step_b[0][s_c]
    near &= b[1] <= step_b[3][s_c]
    near &= b[3] >= step_b[1][s_c]
    cc, kk = np.nonzero(near)
    if len(kk) == 0:
        return none
    mm = cand[cc]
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
        return none
    fi = ff if shift is not None else np.zeros_like(ff)
    blo, bhi = lo[kk, tt, fi], hi[kk, tt, fi]
    ibx = ob[mm]
    ok = (ibx[:, 0] <= bhi[:, 0]) & (ibx[:, 2] >= blo[:, 0]) & (ibx[:, 1] <= bhi[:, 1]) & (ibx[:, 3] >= blo[:, 1])
    kk, mm, ff, tt = kk[ok], mm[ok], ff[ok], tt[ok]
    boxes = corners[kk, tt]  # (P, 4, 2)
    if shift is not None:
        boxes = boxes + shift[kk, tt, ff][:, None, :]
    if edge_tol_m is None:
        hit = rectangles_intersect(boxes, obs.obj_corners[mm])
        return kk[hit], tt[hit], ff[hit], mm[hit]
    hit, edge = rectangles_intersect(boxes, obs.obj_corners[mm], edge_tol_m)
    keep = hit | edge
    return kk[keep], tt[keep], ff[keep], mm[keep], hit[keep], edge[keep]


def _relative_angle(ego_xy: np.ndarray, ego_heading: np.ndarray, target_xy: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """arccos of the angle between the ego heading and ego -> target (nuPlan get_agent_relative_angle).

    NaN where the target coincides with the ego point (then neither ahead nor behind), as upstream, and
    where the unit-vector dot product rounds beyond +-1 (a target on the heading line: a knife edge).
    Returns:
        (angle (N,) rad, dot (N,)).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = target_xy - ego_xy
        norm = np.sqrt(vec[..., 0] ** 2 + vec[..., 1] ** 2)
        unit = vec / norm[..., None]
        dot = np.cos(ego_heading) * unit[..., 0] + np.sin(ego_heading) * unit[..., 1]
        return np.arccos(dot), dot


def _ahead_behind_edges(rel: np.ndarray, dot: np.ndarray, config: PDMConfig) -> tuple[np.ndarray, np.ndarray]:
    """Knife edges of nuPlan's `is_agent_ahead` (rel < 30 deg) and `is_agent_behind` (rel > 150 deg): the unit dot
    product within `unit_dot_tol` of +1 (ahead: arccos 0 or NaN) or -1 (behind: pi or NaN), or the angle within
    `angle_tol_rad` of the threshold. Returns (ahead edge (N,), behind edge (N,))."""
    kn = config.knife_edge
    ahead = ((dot >= 1.0 - kn.unit_dot_tol)
             | (np.abs(rel - np.deg2rad(config.agent_ahead_angle_deg)) <= kn.angle_tol_rad))
    behind = ((dot <= -1.0 + kn.unit_dot_tol)
              | (np.abs(rel - np.deg2rad(config.agent_behind_angle_deg)) <= kn.angle_tol_rad))
    return ahead, behind


def inset_rectangles(corners: np.ndarray, d: float) -> np.ndarray:
    """Rectangles moved inwards by d on every side (d < 0: outwards).

    Args:
        corners: (..., 4, 2) in FL, RL, RR, FR order.
    Returns:
        (..., 4, 2).
    """
    fwd = corners[..., 0, :] - corners[..., 1, :]
    left = corners[..., 0, :] - corners[..., 3, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = fwd / np.linalg.norm(fwd, axis=-1, keepdims=True) * d
        v = left / np.linalg.norm(left, axis=-1, keepdims=True) * d
    u, v = np.nan_to_num(u), np.nan_to_num(v)
    return np.stack([corners[..., 0, :] - u - v, corners[..., 1, :] + u - v,
                     corners[..., 2, :] + u + v, corners[..., 3, :] - u + v], axis=-2)


def _first_per_group(group: np.ndarray, *order_keys: np.ndarray) -> np.ndarray:
    """Indices of the first element (lexicographic by order_keys) of each group."""
    if len(group) == 0:
        return np.zeros(0, np.int64)
    order = np.lexsort(tuple(reversed(order_keys)) + (group,))
    g = group[order]
    first = np.concatenate([[True], g[1:] != g[:-1]])
    return order[first]


def _deciding_pairs(group: np.ndarray, order_keys: tuple[np.ndarray, ...], masks: list[np.ndarray]
                    ) -> list[np.ndarray]:
    """Per pair set (a (P,) mask), the indices of the first pair (by order_keys) of each group: the pair that
    decides under the "first contact of a track decides" reduction of upstream's ignore-set loops. Pair sets
    equal to the first one (no knife edge among the pairs: the usual case) are returned as it, not re-sorted."""
    out = []
    for msk in masks:
        if out and np.array_equal(msk, masks[0]):
            out.append(out[0])
            continue
        idx = np.nonzero(msk)[0]
        out.append(idx[_first_per_group(group[idx], *(key[idx] for key in order_keys))])
    return out


def _outcome_changes(actual: np.ndarray, outcome, firsts: list[np.ndarray], classes: tuple[np.ndarray, ...]
                     ) -> np.ndarray:
    """(K,) whether `outcome(first pairs, classification)` differs from `actual` for any pair set of `firsts` and
    any classification of `classes` (duplicates and the actual combination are not re-evaluated)."""
    pair_sets = [f for i, f in enumerate(firsts) if all(f is not g for g in firsts[:i])]
    kinds = [c for i, c in enumerate(classes) if not any(np.array_equal(c, d) for d in classes[:i])]
    variants = [outcome(f, c) for f in pair_sets for c in kinds if not (f is firsts[0] and c is classes[0])]
    return unstable_mod.changed(actual, *variants)


def _min_over_pairs(k: int, cand: np.ndarray, value: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """(K,) 1 lowered by np.minimum to value where bad, per candidate index."""
    out = np.ones(k, dtype=np.float64)
    np.minimum.at(out, cand[bad], value[bad])
    return out


# --------------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------------


def _collision_fault(states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation, config: PDMConfig,
                     kk: np.ndarray, tt: np.ndarray, m: np.ndarray, u: np.ndarray, edges: bool
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At-fault classification of contacts (`get_collision_type`): at fault unless the ego is stopped, at fault
    when the track is stopped, else when the track is not behind and the front bumper touches it or the ego is in
    several lanes / off-road. With `edges`, also the classification with every knife-edge test resolved against
    (lo) and towards (hi) at fault; else lo = hi = the classification.

    Returns:
        at_fault, at_fault_lo, at_fault_hi (P,) bool.
    """
    kn = config.knife_edge
    st = states[kk, tt]
    ego_speed = np.hypot(st[:, StateIndex.VELOCITY_X], st[:, StateIndex.VELOCITY_Y])
    thr = config.collision_stopped_speed_mps
    stopped_ego = ego_speed <= thr
    agent = obs.track_is_agent[u]
    stopped_track = ~agent | (obs.track_speed[u] <= thr)
    centroid = shapely.get_coordinates(shapely.centroid(obs.obj_polygons[m]))
    rel, dot = _relative_angle(st[:, :2], st[:, StateIndex.HEADING], centroid)
    behind = rel > np.deg2rad(config.agent_behind_angle_deg)
    bumper_xy = np.stack([coords[kk, tt, 0], coords[kk, tt, 3]], axis=1)
    front = shapely.intersects(shapely.linestrings(bumper_xy), obs.obj_polygons[m])
    lateral = areas.multiple_lanes[kk, tt] | areas.non_drivable[kk, tt]
    at_fault = ~stopped_ego & (stopped_track | (~behind & (front | lateral)))
    if not edges:
        return at_fault, at_fault, at_fault
    e_ego = np.abs(ego_speed - thr) <= kn.speed_tol_mps
    e_track = agent & (np.abs(obs.track_speed[u] - thr) <= kn.speed_tol_mps)
    _, e_behind = _ahead_behind_edges(rel, dot, config)
    # bumper, where it can decide: a hit is robust when the bumper still crosses the object moved inwards by the
    # tolerance, a miss when it misses the object moved outwards
    e_front = np.zeros(len(kk), dtype=bool)
    decides = (~(stopped_ego & ~e_ego) & ~(stopped_track & ~e_track) & ~(behind & ~e_behind) & ~lateral)
    if decides.any():
        i = np.nonzero(decides)[0]
        bumper = shapely.linestrings(bumper_xy[i])
        corners = obs.obj_corners[m[i]]
        grown = shapely.intersects(bumper, polygons_from_corners(inset_rectangles(corners, -kn.distance_tol_m)))
        shrunk = shapely.intersects(bumper, polygons_from_corners(inset_rectangles(corners, kn.distance_tol_m)))
        e_front[i] = np.where(front[i], ~shrunk, grown)
    lo = ~(stopped_ego | e_ego) & ((stopped_track & ~e_track)
                                   | (~(behind | e_behind) & ((front & ~e_front) | lateral)))
    hi = ~(stopped_ego & ~e_ego) & ((stopped_track | e_track)
                                    | (~(behind & ~e_behind) & ((front | e_front) | lateral)))
    return at_fault, lo, hi


def no_at_fault_collisions(states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation,
                           config: PDMConfig, *, return_unstable: bool = False) -> tuple[np.ndarray, ...]:
    """NC (spec 3.1) and the (K,) TLC-by-track-token flag (tracks whose token starts with "red_light").

    Args:
        states: (K, T, 11); coords: (K, T, 5, 2); areas: EgoAreas; obs: Observation; config.
        return_unstable: also say which candidates' NC and red-track flag sit on a knife edge (contacts within
            `distance_tol_m` of touching, the classification tests of `_collision_fault`), i.e. would change
            under some resolution of them.
    Returns:
        nc (K,) in {0, 0.5, 1}; red_prefix_hit (K,) bool; with return_unstable also nc_unstable (K,) bool and
        red_prefix_unstable (K,) bool.
    """
    k, t = states.shape[:2]
    valid = np.broadcast_to((np.arange(t) < obs.num_steps)[None, :, None], (k, t, 1))
    tol = config.knife_edge.distance_tol_m if return_unstable else None
    found = dense_box_hits(coords[:, :, :4], valid, np.zeros(1, np.int64), obs, edge_tol_m=tol)
    kk, tt, _, m = found[:4]
    hit, edge = found[4:] if return_unstable else (np.ones(len(kk), bool), np.zeros(len(kk), bool))
    nc = np.ones(k, dtype=np.float64)
    red_hit = np.zeros(k, dtype=bool)
    nc_unstable = np.zeros(k, dtype=bool)
    red_unstable = np.zeros(k, dtype=bool)

    def result():
        return (nc, red_hit, nc_unstable, red_unstable) if return_unstable else (nc, red_hit)

    if len(kk) == 0:
        return result()
    u = obs.obj_track[m]
    red = obs.track_red_prefix[u]
    red_hit[kk[red & hit]] = True
    if return_unstable:  # hit by a red-light track: unstable unless one such contact is robust, or none is close
        robust = np.zeros(k, dtype=bool)
        robust[kk[red & hit & ~edge]] = True
        close = np.zeros(k, dtype=bool)
        close[kk[red & edge]] = True
        red_unstable = close & ~robust
    keep = ~obs.track_skip[u]
    m, u, kk, tt, hit, edge = m[keep], u[keep], kk[keep], tt[keep], hit[keep], edge[keep]
    if len(kk) == 0:
        return result()
    group = kk * (len(obs.track_speed) + 1) + u
    # pair sets: the contacts; with knife edges also the sure contacts and every possible one
    masks = [hit, hit & ~edge, hit | edge] if return_unstable else [hit]
    firsts = _deciding_pairs(group, (tt,), masks)
    need = np.unique(np.concatenate(firsts))
    fault = _collision_fault(states, coords, areas, obs, config, kk[need], tt[need], m[need], u[need],
                             return_unstable)
    value = np.where(obs.track_is_agent[u], 0.0, 0.5)

    def nc_of(first: np.ndarray, at_fault: np.ndarray) -> np.ndarray:
        return _min_over_pairs(k, kk[first], value[first], at_fault[np.searchsorted(need, first)])

    nc = nc_of(firsts[0], fault[0])
    if return_unstable:
        nc_unstable = _outcome_changes(nc, nc_of, firsts, fault)
    return result()


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC (spec 3.2): 0 if any step has a corner off the drivable area. Returns (K,)."""
    return np.where(areas.non_drivable.any(axis=-1), 0.0, 1.0)


def driving_direction_compliance(coords: np.ndarray, areas: EgoAreas, config: PDMConfig, *,
                                 return_unstable: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """DDC (spec 3.3): max over 11-sample windows of the oncoming progress; v2 exempts intersections.

    Args:
        coords: (K, T, 5, 2); areas: EgoAreas; config.
        return_unstable: also say which candidates' worst window lies within `distance_tol_m` of a threshold.
    Returns:
        (K,) in {0, 0.5, 1}; with return_unstable also (K,) bool.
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
    ddc = np.where(worst < config.driving_direction_compliance_threshold_m, 1.0,
                   np.where(worst < config.driving_direction_violation_threshold_m, 0.5, 0.0))
    if not return_unstable:
        return ddc
    tol = config.knife_edge.distance_tol_m
    edge = ((np.abs(worst - config.driving_direction_compliance_threshold_m) <= tol)
            | (np.abs(worst - config.driving_direction_violation_threshold_m) <= tol))
    return ddc, edge


def traffic_light_compliance(coords: np.ndarray, obs: Observation, red_prefix_hit: np.ndarray,
                             config: PDMConfig | None = None, red_prefix_unstable: np.ndarray | None = None
                             ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """TLC (spec 3.4): 0 if the ego polygon intersects a red-light polygon at any step.

    Args:
        coords: (K, T, 5, 2); obs; red_prefix_hit: (K,) from `no_at_fault_collisions`.
        config, red_prefix_unstable: given, also say which candidates' TLC sits on a knife edge (an ego box within
            `distance_tol_m` of touching a red-light polygon, or the red-track flag unstable) where that decides.
    Returns:
        (K,); with config, also (K,) bool.
    """
    k, t = coords.shape[:2]
    tlc = np.where(red_prefix_hit, 0.0, 1.0)
    with_edges = config is not None
    tol = config.knife_edge.distance_tol_m if with_edges else 0.0
    robust = np.zeros(k, dtype=bool)  # a red-light contact that no knife edge can undo
    close = np.zeros(k, dtype=bool) if red_prefix_unstable is None else np.asarray(red_prefix_unstable, bool).copy()
    robust |= red_prefix_hit & ~close

    def result():
        return (tlc, close & ~robust) if with_edges else tlc

    if len(obs.red_step) == 0:
        return result()
    # the ego boxes of step s are coords[:, s]: bounding-box test of every red instance against the K boxes
    # of its step at once (touching kept, grown by the knife-edge tolerance), shapely decides the surviving pairs
    rs = np.nonzero((obs.red_step >= 0) & (obs.red_step < t))[0]
    if len(rs) == 0:
        return result()
    lo, hi = corner_bounds(coords[:, :, :4])  # (K, T, 2)
    st = obs.red_step[rs]
    rb = obs.red_bounds[rs]  # (R, 4)
    l, h = lo[:, st] - tol, hi[:, st] + tol  # (K, R, 2)
    near = ((rb[None, :, 0] <= h[..., 0]) & (rb[None, :, 2] >= l[..., 0])
            & (rb[None, :, 1] <= h[..., 1]) & (rb[None, :, 3] >= l[..., 1]))
    kk, ri = np.nonzero(near)
    if len(kk) == 0:
        return result()
    boxes = coords[kk, st[ri], :4]
    reds = obs.red_polygons[rs[ri]]
    hit = shapely.intersects(polygons_from_corners(boxes), reds)
    tlc[kk[hit]] = 0.0
    if with_edges:  # a hit is robust when the box moved inwards by tol still hits; a miss when moved outwards misses
        sure = np.zeros(len(kk), dtype=bool)
        maybe = np.zeros(len(kk), dtype=bool)
        if hit.any():
            sure[hit] = shapely.intersects(polygons_from_corners(inset_rectangles(boxes[hit], tol)), reds[hit])
        if (~hit).any():
            maybe[~hit] = shapely.intersects(polygons_from_corners(inset_rectangles(boxes[~hit], -tol)), reds[~hit])
        robust[kk[sure]] = True
        close[kk[(hit & ~sure) | maybe]] = True
    return result()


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


def near_layer_edge(xy: np.ndarray, map_index: MapIndex, layer_mask: np.ndarray, tol_m: float) -> np.ndarray:
    """(N,) whether each point lies within tol_m of the boundary of a polygon of a layer (a knife edge of
    `points_in_layer`). For few points (the deciding contacts of TTC)."""
    out = np.zeros(len(xy), dtype=bool)
    idx = np.nonzero(layer_mask)[0]
    if len(xy) == 0 or len(idx) == 0:
        return out
    edges = shapely.boundary(map_index.polygons[idx])
    return shapely.dwithin(edges[None, :], shapely.points(xy)[:, None], tol_m).any(axis=1)


def time_to_collision(states: np.ndarray, coords: np.ndarray, areas: EgoAreas, obs: Observation,
                      map_index: MapIndex, config: PDMConfig, *, return_unstable: bool = False
                      ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """TTC within bound (spec 3.6), with its own ignore set and (t outer, offset inner) order.

    Args:
        states: (K, T, 11); coords: (K, T, 5, 2); areas; obs; map_index; config.
        return_unstable: also say which candidates' TTC sits on a knife edge: a projected box within
            `distance_tol_m` of touching an object, the ego speed at the moving threshold, the ahead / behind tests
            (`_ahead_behind_edges`) or the rear axle on an intersection edge, where resolving it changes TTC.
    Returns:
        (K,) in {0, 1}; with return_unstable also (K,) bool.
    """
    k, t = states.shape[:2]
    kn = config.knife_edge
    ttc = np.ones(k, dtype=np.float64)
    unstable = np.zeros(k, dtype=bool)
    offsets = np.asarray(config.ttc_offsets_steps, dtype=np.int64)
    last = min(config.ttc_last_step, t - 1)
    n_t = last + 1
    speed = np.hypot(states[..., StateIndex.VELOCITY_X], states[..., StateIndex.VELOCITY_Y])  # (K, T)
    h = states[..., StateIndex.HEADING]
    dxy = np.stack([np.cos(h) * speed, np.sin(h) * speed], axis=-1)  # (K, T, 2)
    delta_t = offsets.astype(np.float64) * config.dt_s  # (F,)
    # (K, n_t, F) projected boxes = ego box + dxy * delta_t; only boxes of moving ego are relevant
    shift = dxy[:, :n_t, None, :] * delta_t[None, None, :, None]  # (K, n_t, F, 2)
    thr = config.ttc_stopped_speed_mps
    slack = kn.speed_tol_mps if return_unstable else 0.0
    moving = speed[:, :n_t] >= thr - slack  # (K, n_t)
    valid = moving[:, :, None] & ((np.arange(n_t)[:, None] + offsets[None, :]) < obs.num_steps)[None]
    found = dense_box_hits(coords[:, :n_t, :4], valid, offsets, obs, shift,
                           edge_tol_m=kn.distance_tol_m if return_unstable else None)
    pk, pt, pf, m = found[:4]

    def result():
        return (ttc, unstable) if return_unstable else ttc

    if len(pk) == 0:
        return result()
    hit, edge = found[4:] if return_unstable else (np.ones(len(pk), bool), np.zeros(len(pk), bool))
    u = obs.obj_track[m]
    keep = ~obs.track_skip[u]
    pk, pt, pf, m, u, hit, edge = pk[keep], pt[keep], pf[keep], m[keep], u[keep], hit[keep], edge[keep]
    if len(pk) == 0:
        return result()
    group = pk * (len(obs.track_speed) + 1) + u
    if return_unstable:
        v = speed[pk, pt]
        moving_edge = np.abs(v - thr) <= kn.speed_tol_mps
        counts = hit & (v >= thr)
        masks = [counts, counts & ~edge & ~moving_edge, np.ones(len(pk), bool)]
    else:
        masks = [hit]
    firsts = _deciding_pairs(group, (pt, pf), masks)
    need_i = np.unique(np.concatenate(firsts))
    dk, dt_ = pk[need_i], pt[need_i]
    st = states[dk, dt_]
    centroid = shapely.get_coordinates(shapely.centroid(obs.obj_polygons[m[need_i]]))
    rel, dot = _relative_angle(st[:, :2], st[:, StateIndex.HEADING], centroid)
    ahead = rel < np.deg2rad(config.agent_ahead_angle_deg)
    behind = rel > np.deg2rad(config.agent_behind_angle_deg)
    lanes = areas.multiple_lanes[dk, dt_] | areas.non_drivable[dk, dt_]
    e_ahead, e_behind = _ahead_behind_edges(rel, dot, config) if return_unstable else (None, None)
    # the intersection layer is only read where it decides (not ahead, not behind: either way on a knife edge)
    need = ~lanes & ~(ahead & ~e_ahead) & ~(behind & ~e_behind) if return_unstable else ~ahead & ~lanes & ~behind
    inter = np.zeros(len(need_i), dtype=bool)
    if need.any():
        inter[need] = points_in_layer(st[need, :2], map_index, map_index.is_intersection)
    area = lanes | inter
    danger = ahead | (area & ~behind)

    def ttc_of(first: np.ndarray, dangerous: np.ndarray) -> np.ndarray:
        return _min_over_pairs(k, pk[first], np.zeros(len(first)), dangerous[np.searchsorted(need_i, first)])

    ttc = ttc_of(firsts[0], danger)
    if return_unstable:
        e_inter = np.zeros(len(need_i), dtype=bool)
        if need.any():
            e_inter[need] = near_layer_edge(st[need, :2], map_index, map_index.is_intersection, kn.distance_tol_m)
        lo = (ahead & ~e_ahead) | ((lanes | (inter & ~e_inter)) & ~(behind | e_behind))
        hi = (ahead | e_ahead) | ((area | e_inter) & ~(behind & ~e_behind))
        unstable = _outcome_changes(ttc, ttc_of, firsts, (danger, lo, hi))
    return result()


def lane_keeping(coords: np.ndarray, areas: EgoAreas, map_index: MapIndex, config: PDMConfig, *,
                 return_unstable: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """LK (spec 3.7): 0 if the centre is > 0.5 m from the centerline for 20 consecutive non-intersection steps.

    Args:
        coords: (K, T, 5, 2); areas; map_index; config.
        return_unstable: also say which candidates' LK changes when the centres within `distance_tol_m` of the
            0.5 m limit are taken as near or as deviating.
    Returns:
        (K,) in {0, 1}; with return_unstable also (K,) bool.
    """
    k, t = coords.shape[:2]
    center = coords[:, :, 4].reshape(-1, 2)
    grid = centerline_grid(map_index, config.lane_keeping_deviation_limit_m)
    tol = config.knife_edge.distance_tol_m if return_unstable else None
    found = points_near_polyline(center, map_index.centerline, grid, edge_tol_m=tol)
    near, edge = (found[0].reshape(k, t), found[1].reshape(k, t)) if return_unstable else (found.reshape(k, t), None)
    need = int(np.ceil(config.lane_keeping_horizon_window_s / config.dt_s))
    inter = areas.center_in_intersection

    def failed(deviates: np.ndarray) -> np.ndarray:
        run = np.zeros(k, dtype=np.int64)
        out = np.zeros(k, dtype=bool)
        for i in range(t):
            run = np.where(inter[:, i], run, np.where(deviates[:, i], run + 1, 0))
            out |= run >= need
        return out

    lk = np.where(failed(~near), 0.0, 1.0)
    if not return_unstable:
        return lk
    unstable = np.zeros(k, dtype=bool)
    rows = np.nonzero(edge.any(axis=1))[0]
    if len(rows):
        lo = failed(~near & ~edge)[rows]
        hi = failed(~near | edge)[rows]
        unstable[rows] = (lo != (lk[rows] == 0.0)) | (hi != (lk[rows] == 0.0))
    return lk, unstable
