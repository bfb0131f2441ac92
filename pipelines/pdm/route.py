"""Route correction, route lanes, the starting lane and the PDM centerline of one scene.

Reproduces the PDM-Closed internals NAVSIM's metric cache stores (shared/spec/navsim-metrics.md 2.3;
upstream `pdm_planner/utils/route_utils.py::route_roadblock_correction`, `graph_search/bfs_roadblock.py`,
`graph_search/dijkstra.py`, `abstract_pdm_planner.py` and `utils/pdm_path.py`, identical at main @ 0a380a9
and tag v1.1), restated over the `pipelines.scenes.maps` API:

- route blocks: the log's `roadblock_ids`, de-duplicated in order, each resolved as a roadblock first and a
  roadblock connector second; the route lanes are their interior edges (lanes / lane connectors);
- correction: starting-block candidates from a 1 m axis-aligned box around the rear axle (heading error
  < pi/4 and distance < 3 m to the nearest baseline vertex of an interior edge), a backward BFS (depth 15)
  when the start block is off-route, else a forward BFS (depth 30) to one of the first three route blocks;
  gaps between consecutive blocks bridged by a forward BFS (depth 30, inserted only for paths of >= 3
  blocks); loops cut at the first roadblock connector overlapping an earlier one by more than 1 m^2;
- starting lane: on-route edges whose polygon the rear-axle point intersects, smallest heading error to
  the nearest baseline vertex; fallback: an on-route edge containing the ego centre, else the closest;
- centerline: Dijkstra over on-route edges (cost = baseline length, initial cost 1) to any edge of the last
  block of a 30-block window from the current one (deepest, cheapest expanded edge if not found); the
  edges' discrete baseline paths concatenated into a `PDMPath` (headings unwrapped).

Units: metres, radians, global (map UTM) frame.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Point
from shapely.ops import substring as _shapely_substring

from pipelines.core.errors import MissingDataError
from pipelines.core.geometry import normalize_angle

HEADING_ERROR_THRESH_RAD = np.pi / 4
DISPLACEMENT_ERROR_THRESH_M = 3.0
CANDIDATE_BOX_HALF_SIZE_M = 1.0
BFS_DEPTH_BACKWARD = 15
BFS_DEPTH_FORWARD = 30
LOOP_OVERLAP_AREA_M2 = 1.0
CENTERLINE_SEARCH_DEPTH = 30
#: the smallest distance `PDMPath.interpolate` evaluates (upstream clips to [1e-5, length])
PATH_MIN_DISTANCE_M = 1e-5

ROADBLOCK = "roadblock"
ROADBLOCK_CONNECTOR = "roadblock_connector"


class RouteError(MissingDataError):
    """A scene's route cannot be resolved on its map (missing roadblock ids, no lanes, no start lane)."""


# --------------------------------------------------------------------------------------------------
# thin adapter over the maps API (pipelines.scenes.maps)
# --------------------------------------------------------------------------------------------------

def _lookup(fn, fid: str) -> Any:
    try:
        return fn(fid)
    except (KeyError, LookupError, ValueError):
        return None


@dataclass(frozen=True, eq=False)
class Block:
    """A route block: a roadblock or a roadblock connector (`kind`), with the map object behind it."""

    id: str
    kind: str
    obj: Any

    @property
    def polygon(self):
        return self.obj.polygon

    @property
    def interior_ids(self) -> tuple[str, ...]:
        return tuple(str(i) for i in self.obj.interior_ids)

    @property
    def outgoing_ids(self) -> tuple[str, ...]:
        return tuple(str(i) for i in self.obj.outgoing_ids)

    @property
    def incoming_ids(self) -> tuple[str, ...]:
        return tuple(str(i) for i in self.obj.incoming_ids)


def resolve_block(nmap: Any, fid: str) -> Block | None:
    """A roadblock id first, a roadblock-connector id second (NAVSIM's `_load_route_dicts` order)."""
    fid = str(fid)
    obj = _lookup(nmap.roadblock, fid)
    if obj is not None:
        return Block(fid, ROADBLOCK, obj)
    obj = _lookup(nmap.roadblock_connector, fid)
    if obj is not None:
        return Block(fid, ROADBLOCK_CONNECTOR, obj)
    return None


def resolve_edge(nmap: Any, fid: str) -> Any:
    """A lane or lane connector by id (None when neither)."""
    fid = str(fid)
    obj = _lookup(nmap.lane, fid)
    if obj is None:
        obj = _lookup(nmap.lane_connector, fid)
    return obj


def edge_block_id(edge: Any) -> str:
    """The roadblock (lane) or roadblock connector (lane connector) an edge belongs to."""
    rb = getattr(edge, "roadblock_id", None)
    if rb is None:
        rb = getattr(edge, "roadblock_connector_id", None)
    return str(rb)


def edge_discrete_path(edge: Any) -> np.ndarray:
    """(N, 3) discrete baseline path (x, y, heading) of a lane or connector."""
    return np.asarray(edge.discrete_path, dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# route dictionaries and correction
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Route:
    """Ordered route blocks and their interior edges (NAVSIM's route roadblock / lane dicts)."""

    blocks: dict[str, Block]
    lanes: dict[str, Any]

    @property
    def block_ids(self) -> list[str]:
        return list(self.blocks)

    @property
    def lane_ids(self) -> tuple[str, ...]:
        return tuple(self.lanes)


def load_route(nmap: Any, roadblock_ids: Sequence[str], *, token: str = "?") -> Route:
    """Resolve route block ids (duplicates dropped in order) and collect their interior edges.

    Raises:
        RouteError: no ids, or an id that is neither a roadblock nor a roadblock connector of the map.
    """
    ids = list(dict.fromkeys(str(i) for i in roadblock_ids))
    if not ids:
        raise RouteError(f"scene {token} has no route (empty roadblock_ids)",
                         fix="drop scenes without a route (has_route: true in the scene filter)")
    blocks: dict[str, Block] = {}
    lanes: dict[str, Any] = {}
    for fid in ids:
        block = resolve_block(nmap, fid)
        if block is None:
            raise RouteError(f"route roadblock {fid!r} of scene {token} is not in the map",
                             expected="an id of lane_groups_polygons or lane_group_connectors",
                             fix="check that the log's map_location matches the map, or rebuild the map")
        blocks[block.id] = block
        for lid in block.interior_ids:
            edge = resolve_edge(nmap, lid)
            if edge is None:
                raise RouteError(f"interior edge {lid!r} of route block {fid!r} (scene {token}) is not in the map",
                                 fix="rebuild the map: every roadblock's lanes must exist")
            lanes[str(edge.id)] = edge
    return Route(blocks, lanes)


def _nearest_vertex(path: np.ndarray, xy: np.ndarray) -> tuple[int, float]:
    d = ((path[:, :2] - xy[None, :]) ** 2.0).sum(axis=-1) ** 0.5
    i = int(np.argmin(d))
    return i, float(d[i])


def _distance_to_nearest(nmap: Any, layer: str, xy: np.ndarray) -> str | None:
    fid, _ = nmap.nearest(layer, float(xy[0]), float(xy[1]))
    return fid


def current_roadblock_candidates(nmap: Any, rear_axle: np.ndarray, route_block_ids: Iterable[str]
                                 ) -> tuple[Block, list[Block]]:
    """Blocks where the ego is: (most promising block, candidates), as `get_current_roadblock_candidates`.

    Args:
        rear_axle: (3,) global rear-axle pose (x, y, heading).
    """
    route_set = set(route_block_ids)
    xy = np.asarray(rear_axle[:2], dtype=np.float64)
    found = nmap.proximal(("ROADBLOCK", "ROADBLOCK_CONNECTOR"), float(xy[0]), float(xy[1]),
                          CANDIDATE_BOX_HALF_SIZE_M)
    candidates = [Block(str(f), ROADBLOCK, nmap.roadblock(str(f))) for f in found.get("ROADBLOCK", ())]
    candidates += [Block(str(f), ROADBLOCK_CONNECTOR, nmap.roadblock_connector(str(f)))
                   for f in found.get("ROADBLOCK_CONNECTOR", ())]
    if not candidates:
        for layer, kind, getter in (("ROADBLOCK", ROADBLOCK, nmap.roadblock),
                                    ("ROADBLOCK_CONNECTOR", ROADBLOCK_CONNECTOR, nmap.roadblock_connector)):
            fid = _distance_to_nearest(nmap, layer, xy)
            if fid is not None:
                obj = _lookup(getter, fid)
                if obj is not None:
                    candidates.append(Block(fid, kind, obj))
    if not candidates:
        raise RouteError("the map has no roadblocks near the ego", fix="check the map location of the log")

    on_route, on_route_err, others, others_err = [], [], [], []
    block_disp, block_head = [], []
    for block in candidates:
        best_disp, best_head = np.inf, np.inf
        for lid in block.interior_ids:
            edge = resolve_edge(nmap, lid)
            if edge is None:
                continue
            path = edge_discrete_path(edge)
            i, disp = _nearest_vertex(path, xy)
            head = float(np.abs(normalize_angle(path[i, 2] - rear_axle[2])))
            if disp < best_disp:
                best_head, best_disp = head, disp
            if head < HEADING_ERROR_THRESH_RAD and disp < DISPLACEMENT_ERROR_THRESH_M:
                if block.id in route_set:
                    on_route.append(block)
                    on_route_err.append(disp)
                else:
                    others.append(block)
                    others_err.append(disp)
        block_disp.append(best_disp)
        block_head.append(best_head)
    if on_route:
        return on_route[int(np.argmin(on_route_err))], on_route
    if others:
        return others[int(np.argmin(others_err))], others
    return candidates[int(np.argmin(block_disp))], candidates


def bfs_roadblocks(nmap: Any, start_id: str, targets: Sequence[str], max_depth: int, forward: bool = True
                   ) -> tuple[list[Block], bool]:
    """Iterative BFS over the roadblock graph, as `BreadthFirstSearchRoadBlock.search`.

    Returns the path (start .. goal for forward search; goal .. start for backward search) and whether a
    target was reached. Parents are keyed by (id, depth), the last writer wins, as upstream.
    """
    start = resolve_block(nmap, start_id)
    if start is None:
        return [], False
    target_set = {str(t) for t in targets}
    queue: deque = deque([start, None])
    parent: dict[tuple[str, int], Block | None] = {(start.id, 1): None}
    found = False
    end, end_depth, depth = start, 1, 1
    while queue:
        cur = queue.popleft()
        if depth > max_depth:
            break
        if cur is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if cur.id in target_set and depth <= max_depth:
            end, end_depth, found = cur, depth, True
            break
        for nid in (cur.outgoing_ids if forward else cur.incoming_ids):
            nxt = resolve_block(nmap, nid)
            if nxt is None:
                continue
            queue.append(nxt)
            parent[(nxt.id, depth + 1)] = cur
            end, end_depth = nxt, depth + 1
    path = [end]
    node, d = end, end_depth
    while parent.get((node.id, d)) is not None:
        node = parent[(node.id, d)]
        path.append(node)
        d -= 1
    if forward:
        path.reverse()
    return path, found


def _remove_route_loops(blocks: list[Block]) -> list[Block]:
    seen: list[Any] = []
    loop_idx = None
    for idx, block in enumerate(blocks):
        if block.kind != ROADBLOCK_CONNECTOR:
            continue
        if not seen:
            seen.append(block.polygon)
            continue
        tree = shapely.STRtree(seen)
        hits = tree.query(block.polygon)
        for h in hits:
            if seen[int(h)].intersection(block.polygon).area > LOOP_OVERLAP_AREA_M2:
                loop_idx = idx
                break
        if loop_idx:
            break
        seen.append(block.polygon)
    if loop_idx:
        blocks = blocks[:loop_idx]
    return blocks


def correct_route(nmap: Any, rear_axle: np.ndarray, route: Route) -> list[str]:
    """NAVSIM's `route_roadblock_correction`: the corrected list of route block ids.

    Args:
        rear_axle: (3,) global rear-axle pose of the ego at t0.
        route: the uncorrected route (`load_route` of the log's roadblock_ids).
    """
    start, start_candidates = current_roadblock_candidates(nmap, rear_axle, route.block_ids)
    start_ids = [b.id for b in start_candidates]
    blocks = list(route.blocks.values())
    ids = [b.id for b in blocks]

    if start.id not in ids:
        path, found = bfs_roadblocks(nmap, ids[0], start_ids, BFS_DEPTH_BACKWARD, forward=False)
        if found:
            blocks[:0] = path[:-1]
            ids[:0] = [b.id for b in path[:-1]]
        else:
            path, found = bfs_roadblocks(nmap, start.id, ids[:3], BFS_DEPTH_FORWARD, forward=True)
            if found:
                end_idx = int(np.argmax(np.array(ids) == path[-1].id))
                blocks = path + blocks[end_idx + 1:]
                ids = [b.id for b in blocks]

    inserts: dict[int, list[Block]] = {}
    for i in range(len(blocks) - 1):
        if ids[i] in blocks[i + 1].incoming_ids:
            continue
        path, found = bfs_roadblocks(nmap, ids[i], [ids[i + 1]], BFS_DEPTH_FORWARD, forward=True)
        if found and path and len(path) >= 3:
            inserts[i] = path[1:-1]
    offset = 1
    for i, path in inserts.items():
        blocks[i + offset:i + offset] = path
        offset += len(path)

    blocks = _remove_route_loops(blocks)
    return [b.id for b in blocks]


# --------------------------------------------------------------------------------------------------
# PDM path
# --------------------------------------------------------------------------------------------------

class PDMPath:
    """A discrete path (x, y, heading) with arc-length interpolation, as NAVSIM's `PDMPath`.

    Args:
        discrete_path: (N, 3) global poses; headings are unwrapped along the path.
    """

    def __init__(self, discrete_path: np.ndarray):
        states = np.array(discrete_path, dtype=np.float64).reshape(-1, 3)
        self.raw = states.copy()
        states[:, 2] = np.unwrap(states[:, 2], axis=0)
        self.states = states
        seg = np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1)
        self.progress = np.cumsum(np.append(0.0, seg), dtype=np.float64)
        self.linestring = LineString(states[:, :2])

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def interpolate(self, distances: np.ndarray | Sequence[float]) -> np.ndarray:
        """(n, 3) poses at arc lengths (clipped to [1e-5, length]; linear, scipy interp1d semantics).

        Args:
            distances: (n,) metres.
        Returns:
            (n, 3) (x, y, heading) with heading normalised to [-pi, pi]; NaN -> 0 as upstream.
        """
        d = np.clip(np.asarray(distances, dtype=np.float64), PATH_MIN_DISTANCE_M, self.length)
        x = self.progress
        idx = np.clip(np.searchsorted(x, d), 1, len(x) - 1)
        lo, hi = idx - 1, idx
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = (self.states[hi] - self.states[lo]) / (x[hi] - x[lo])[..., None]
            out = slope * (d - x[lo])[..., None] + self.states[lo]
        out[..., 2] = normalize_angle(out[..., 2])
        out[np.isnan(out)] = 0.0
        return out

    def project(self, points: Any) -> np.ndarray:
        """Arc length of the nearest path point (shapely `line_locate_point`)."""
        return shapely.line_locate_point(self.linestring, points)

    def substring(self, start: float, end: float) -> LineString:
        """The sub-line between two arc lengths (vertices in range, else shapely's substring)."""
        start = float(np.clip(start, 0.0, self.length))
        end = float(np.clip(end, 0.0, self.length))
        inside = (start <= self.progress) & (self.progress <= end)
        coords = self.states[inside, :2]
        if len(coords) > 1:
            return LineString(coords)
        return _shapely_substring(self.linestring, start, end)


def parallel_path(discrete_path: np.ndarray, offset_m: float) -> np.ndarray:
    """(N, 3) path shifted `offset_m` to the left (+) of each pose's heading (`parallel_discrete_path`)."""
    p = np.asarray(discrete_path, dtype=np.float64)
    theta = p[:, 2] + np.pi / 2
    return np.stack([p[:, 0] + np.cos(theta) * offset_m, p[:, 1] + np.sin(theta) * offset_m, p[:, 2]], axis=-1)


# --------------------------------------------------------------------------------------------------
# starting lane and centerline
# --------------------------------------------------------------------------------------------------

def starting_lane(route: Route, rear_axle: np.ndarray, center: np.ndarray, footprint: Any,
                  drivable_tokens: np.ndarray, drivable_tree: shapely.STRtree) -> Any:
    """The on-route edge PDM starts from (`AbstractPDMPlanner._get_starting_lane`).

    Args:
        rear_axle: (3,) ego rear-axle pose; center: (2,) ego centre; footprint: ego polygon.
        drivable_tokens: (D,) tokens of the drivable map; drivable_tree: its STRtree (node capacity 10).
    """
    hits = drivable_tree.query(Point(float(rear_axle[0]), float(rear_axle[1])), predicate="intersects")
    lanes, errors = [], []
    for h in hits:
        tok = str(drivable_tokens[int(h)])
        if tok in route.lanes:
            edge = route.lanes[tok]
            path = edge_discrete_path(edge)
            i, _ = _nearest_vertex(path, np.asarray(rear_axle[:2], dtype=np.float64))
            lanes.append(edge)
            errors.append(float(np.abs(normalize_angle(path[i, 2] - rear_axle[2]))))
    if lanes:
        return lanes[int(np.argmin(np.abs(errors)))]
    best, best_d = None, np.inf
    c = Point(float(center[0]), float(center[1]))
    for edge in route.lanes.values():
        if edge.polygon.contains(c):
            best = edge
            break
        d = edge.polygon.distance(footprint)
        if d < best_d:
            best, best_d = edge, d
    return best


def dijkstra_lanes(nmap: Any, start: Any, candidate_ids: Sequence[str], target_block_id: str
                   ) -> tuple[list[Any], bool]:
    """Shortest lane path (baseline-length costs, start cost 1) to any edge of `target_block_id`."""
    candidates = set(candidate_ids)
    queue, frontier, dist, depth = [start], [str(start.id)], [1.0], [1]
    parent: dict[str, Any] = {str(start.id): None}
    expanded, expanded_ids, expanded_dist, expanded_depth = [], set(), [], []
    exp_list = []
    found, end = False, start
    while queue:
        d, idx = min((v, i) for i, v in enumerate(dist))
        cur, cur_depth = queue[idx], depth[idx]
        del dist[idx], queue[idx], frontier[idx], depth[idx]
        if edge_block_id(cur) == str(target_block_id):
            end, found = cur, True
            break
        expanded.append(cur)
        expanded_ids.add(str(cur.id))
        exp_list.append(str(cur.id))
        expanded_dist.append(d)
        expanded_depth.append(cur_depth)
        for nid in cur.outgoing_ids:
            nid = str(nid)
            if nid not in candidates:
                continue
            nxt = resolve_edge(nmap, nid)
            if nxt is None:
                continue
            alt = d + float(nxt.baseline.length)
            if nid not in expanded_ids and nid not in frontier:
                parent[nid] = cur
                queue.append(nxt)
                frontier.append(nid)
                dist.append(alt)
                depth.append(cur_depth + 1)
            elif nid in frontier:
                j = frontier.index(nid)
                if alt < dist[j]:
                    parent[nid] = cur
                    dist[j] = alt
                    depth[j] = cur_depth + 1
    if not found:
        max_depth = max(expanded_depth)
        at_max = [i for i, v in enumerate(expanded_depth) if v == max_depth]
        _, j = min((expanded_dist[i], k) for k, i in enumerate(at_max))
        end = expanded[at_max[j]]
    path = [end]
    while parent.get(str(path[-1].id)) is not None:
        path.append(parent[str(path[-1].id)])
    path.reverse()
    return path, found


def centerline_path(nmap: Any, route: Route, start: Any) -> tuple[np.ndarray, list[str]]:
    """The PDM centerline: discrete paths of the Dijkstra lane plan, concatenated.

    Returns:
        (C, 3) raw concatenated discrete path (headings as in the map) and the lane ids of the plan.
    """
    ids = route.block_ids
    blocks = list(route.blocks.values())
    start_idx = int(np.argmax(np.array(ids) == edge_block_id(start)))
    window = blocks[start_idx:start_idx + CENTERLINE_SEARCH_DEPTH]
    plan, _ = dijkstra_lanes(nmap, start, list(route.lanes), window[-1].id)
    path = np.concatenate([edge_discrete_path(e) for e in plan], axis=0)
    return path, [str(e.id) for e in plan]
