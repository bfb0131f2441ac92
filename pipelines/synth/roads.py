"""Procedural road networks for the synthetic world: lanes, connectors, roadblocks, intersections, lights.

What it computes: a jittered grid of junctions joined by two-way roads (straight, or bowed away from the
node-to-node line in between and running along it at the junctions) with one to three lanes per direction (~3.5 m wide), four-way, T and L junctions with lane
connectors, signalised junctions (three or more arms) with two-phase signals (opposing approaches green
together, left turns permissive: they yield to oncoming traffic; green, amber, all-red; cycle ~27-34 s, reds ~13-20 s,
independent offsets per junction), mid-block
crosswalks, walkways and kerbs along the road edges, and carparks beside some roads. The graph follows
nuPlan's semantics (shared/spec/nuplan-formats.md sections 4 and 8): a roadblock (lane group) is one
direction of one road (its polygon covers the lanes, the paved shoulder up to the kerb and its half of the
painted median between the two directions, which the innermost lane's polygon reaches over), lanes are
ordered left (index 0, next to the median) to right, a lane connector joins the end of one lane (its exit
lane) to the start of another (its entry lane), baselines run in the driving direction, and every fid is
unique across all layers of a map.

Units: metres, radians, seconds; coordinates in the city's UTM frame (origin near real values).
Everything is deterministic for a `numpy.random.Generator`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

#: UTM EPSG code and a synthetic origin (metres) per nuPlan city (near the real cities' coordinates).
CITY_FRAMES: dict[str, tuple[int, tuple[float, float]]] = {
    "us-nv-las-vegas-strip": (32611, (664200.0, 3997200.0)),
    "us-pa-pittsburgh-hazelwood": (32617, (589400.0, 4473300.0)),
    "us-ma-boston": (32619, (331500.0, 4690150.0)),
    "sg-one-north": (32648, (364900.0, 143200.0)),
}

# fid ranges (unique across all layers of one map)
FID_BASE = {"roadblock": 10_000, "lane": 20_000, "roadblock_connector": 30_000, "connector": 40_000,
            "boundary": 50_000, "intersection": 60_000, "stop": 70_000, "crosswalk": 80_000,
            "walkway": 85_000, "carpark": 90_000, "baseline": 100_000, "road_segment": 110_000,
            "generic": 120_000, "traffic_light": 130_000, "connector_polygon": 140_000}


@dataclass(frozen=True)
class NetworkConfig:
    """Parameters of one procedural network (units in the names)."""

    grid_nodes_x: int = 4
    grid_nodes_y: int = 3
    block_length_m: float = 160.0
    jitter_m: float = 6.0
    curved_road_probability: float = 0.4
    #: the steepest heading change of a curved road against its node-to-node chord (at both ends the road
    #: runs along the chord, so that NAVSIM's TTC, which projects the ego along its heading, does not point
    #: a car crossing a junction at the queue waiting on the far side)
    max_bend_deg: float = 10.0
    edge_removal_probability: float = 0.15
    lane_width_m: float = 3.5
    lane_width_jitter_m: float = 0.2
    lanes_per_direction_probs: tuple[float, ...] = (0.35, 0.45, 0.2)
    shoulder_width_m: float = 2.4
    #: a painted (flush, drivable) median between the two directions of a road, each half in its direction's
    #: innermost lane polygon (`Lane.left_extent_m`) and so in its roadblock: NAVSIM's TTC projects the ego
    #: 0.9 s straight ahead along its heading, which mid-turn and on a bend points across the lane beside the
    #: ego's, at the traffic rounding the corner the other way or waiting at the crossing road's line; 1.2 m
    #: moves that traffic out of the projection's reach
    median_width_m: float = 1.2
    walkway_width_m: float = 3.0
    #: junction size beyond the widest arm (sets the corner radii; 9.5 m gave gentler turns but long queues)
    junction_margin_m: float = 7.0
    junction_mouth_m: float = 8.0  # how far into each arm the intersection polygon reaches
    #: no parked car within this distance of a road's ends (the junctions), as parking near a junction is
    #: banned in most cities: NAVSIM re-simulates every frame from zero steering, so a frame taken mid-turn
    #: swings wide and back over the next ~25 m, and its TTC projects the ego 0.9 s ahead along its heading
    #: (about 12 m at the speed it leaves a junction with: at 20 m, then 30 m, the parked cars just past a
    #: turn still failed it; slots are still drawn from 8 m, so the rest of the map is the same as without
    #: the rule)
    parking_clear_m: float = 40.0
    crosswalk_probability: float = 0.35
    crosswalk_width_m: float = 4.0
    carpark_probability: float = 0.25
    sample_spacing_m: float = 1.0
    #: two-phase signal timing: the main road's green and the side road's green are drawn per junction in
    #: these ranges; each green is followed by amber (logged as not red) and an all-red interval
    main_green_s: tuple[float, float] = (11.0, 15.0)
    side_green_s: tuple[float, float] = (8.0, 11.0)
    amber_s: float = 3.0
    all_red_s: float = 1.0
    stop_polygon_depth_m: float = 2.0


@dataclass
class Lane:
    """A lane or a lane connector (kind "lane" / "connector"); xy is its baseline in driving direction."""

    fid: int
    kind: str
    xy: np.ndarray            # (M, 2)
    s: np.ndarray             # (M,) arc length
    heading: np.ndarray       # (M,)
    curvature: np.ndarray     # (M,) 1/m, signed (left positive)
    width_m: float
    speed_limit_mps: float
    group_fid: int            # roadblock or roadblock connector
    lane_index: int = 0
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left_fid: int | None = None
    right_fid: int | None = None
    oncoming_fid: int | None = None   # for lane_index 0: lane 0 of the opposite direction (same road)
    intersection_fid: int | None = None
    turn: str = ""
    lit: bool = False
    phase: int = -1                   # signal phase group (0 main road, 1 side road) at its intersection
    yield_to: tuple[int, ...] = ()    # permissive left turns: lanes/connectors of oncoming traffic to yield to
    stop_fid: int | None = None
    left_boundary_fid: int = 0
    right_boundary_fid: int = 0
    crosswalks: list[tuple[float, float, int]] = field(default_factory=list)  # (s_start, s_end, crosswalk fid)
    edge: int = -1                    # road edge index (lanes only)
    #: the polygon reaches this far (m) past the lane's left edge: the innermost lane's half of a painted
    #: median, up to the road's centre line (nuPlan's lanes tile their road: the two directions' innermost
    #: lanes share the centre line as their left boundary, and NAVSIM's scorer counts the ego's centre in no
    #: route lane as in oncoming traffic)
    left_extent_m: float = 0.0

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def polygon(self) -> Polygon:
        left = offset_polyline(self.xy, self.heading, 0.5 * self.width_m + self.left_extent_m)
        right = offset_polyline(self.xy, self.heading, -0.5 * self.width_m)
        return Polygon(np.concatenate([left, right[::-1]]))


@dataclass
class Roadblock:
    fid: int
    kind: str                          # "roadblock" | "roadblock_connector"
    lane_fids: list[int]               # left to right (roadblocks) / any order (connectors)
    from_fid: int | None = None
    to_fid: int | None = None
    intersection_fid: int | None = None
    polygon: Polygon | None = None
    left_boundary_fid: int = 0
    right_boundary_fid: int = 0


@dataclass
class Intersection:
    fid: int
    center: np.ndarray
    polygon: Polygon
    lit: bool
    n_phases: int
    offset_s: float
    connector_fids: list[int] = field(default_factory=list)
    green_s: tuple[float, ...] = ()   # per phase group: green duration (amber and all-red follow)


@dataclass
class Crosswalk:
    fid: int
    polygon: Polygon
    a: np.ndarray        # (2,) one end (outside the road)
    b: np.ndarray        # (2,) other end
    lane_fids: list[int] = field(default_factory=list)


@dataclass
class RoadNetwork:
    """A whole synthetic map (one city)."""

    location: str
    epsg: int
    origin: np.ndarray
    config: NetworkConfig
    lanes: dict[int, Lane]
    roadblocks: dict[int, Roadblock]
    intersections: dict[int, Intersection]
    boundaries: dict[int, LineString]
    stops: dict[int, tuple[Polygon, int, int]]      # fid -> (polygon, lane fid, connector-less flag)
    crosswalks: dict[int, Crosswalk]
    walkways: dict[int, Polygon]
    carparks: dict[int, tuple[Polygon, float]]      # fid -> (polygon, heading)
    kerbs: np.ndarray                                 # (K, 2, 2) kerb segments
    parking_slots: np.ndarray                         # (P, 3) x, y, heading of parked-car slots
    walk_paths: list[np.ndarray]                      # sidewalk polylines (pedestrians walk along)

    def cycle_of(self, inter: Intersection) -> float:
        """Signal cycle (s) of a lit intersection: per phase group green + amber + all-red."""
        c = self.config
        return float(sum(g + c.amber_s + c.all_red_s for g in inter.green_s))

    def light_state(self, connector_fid: int, t_s: float) -> tuple[bool, float]:
        """(is_red, seconds until red) of a lit connector at time t; (False, inf) when unlit.

        Phase groups run in order (green, amber, all-red each); amber counts as not red (as OpenScene logs
        it); "seconds until red" is 0 while red.
        """
        lane = self.lanes[connector_fid]
        if not lane.lit or lane.intersection_fid is None:
            return False, np.inf
        inter = self.intersections[lane.intersection_fid]
        c = self.config
        cycle = self.cycle_of(inter)
        tau = (t_s + inter.offset_s) % cycle
        start = sum(g + c.amber_s + c.all_red_s for g in inter.green_s[:lane.phase])
        open_s = inter.green_s[lane.phase] + c.amber_s
        rel = (tau - start) % cycle
        if rel < open_s:
            return False, open_s - rel
        return True, 0.0

    def lanes_array_cache(self) -> dict[str, np.ndarray]:
        """All baseline points of every lane/connector, concatenated, for nearest-lane queries."""
        if not hasattr(self, "_cache"):
            fids, pts, hdg, s = [], [], [], []
            for f, ln in self.lanes.items():
                fids.append(np.full(len(ln.xy), f))
                pts.append(ln.xy)
                hdg.append(ln.heading)
                s.append(ln.s)
            self._cache = {"fid": np.concatenate(fids), "xy": np.concatenate(pts),
                           "heading": np.concatenate(hdg), "s": np.concatenate(s)}
        return self._cache


# ------------------------------------------------------------------------------------------- geometry
def polyline_frame(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, heading and signed curvature of a polyline.

    Args:
        xy: (M, 2) points, M >= 2.
    Returns:
        s (M,), heading (M,) radians, curvature (M,) 1/m (left turn positive).
    """
    d = np.diff(xy, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    g = np.gradient(xy, s, axis=0) if len(xy) > 2 else np.repeat(d / seg[:, None], 2, axis=0)[:len(xy)]
    heading = np.arctan2(g[:, 1], g[:, 0])
    if len(xy) > 2:
        uh = np.unwrap(heading)
        curvature = np.gradient(uh, s)
    else:
        curvature = np.zeros(len(xy))
    return s, heading, curvature


def resample_polyline(xy: np.ndarray, spacing_m: float) -> np.ndarray:
    """Resample a polyline at (about) equal arc-length spacing, keeping both end points.

    Args:
        xy: (M, 2). Returns: (M', 2).
    """
    d = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(d)])
    n = max(2, int(np.ceil(s[-1] / spacing_m)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])], axis=1)


def offset_polyline(xy: np.ndarray, heading: np.ndarray, offset_m: float | np.ndarray) -> np.ndarray:
    """Shift polyline points along their left normal.

    Args:
        xy: (M, 2); heading: (M,); offset_m: scalar or (M,) metres (positive = left).
    Returns:
        (M, 2).
    """
    n = np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return xy + np.asarray(offset_m)[..., None] * n


def cubic_bezier(p0, p1, p2, p3, n: int = 200) -> np.ndarray:
    """(n, 2) points of a cubic Bezier curve."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + (t ** 3) * p3


def _unit(a: float) -> np.ndarray:
    return np.array([np.cos(a), np.sin(a)])


# ------------------------------------------------------------------------------------------- builder
class _Ids:
    def __init__(self) -> None:
        self.next = dict(FID_BASE)

    def __call__(self, kind: str) -> int:
        self.next[kind] += 1
        return self.next[kind]


def build_network(location: str, config: NetworkConfig, rng: np.random.Generator) -> RoadNetwork:
    """Generate one city's road network.

    Args:
        location: a nuPlan city name (key of CITY_FRAMES).
        config: the network parameters.
        rng: the random generator (the network is a pure function of its state).
    Returns:
        The RoadNetwork, in the city's UTM frame.
    """
    epsg, origin = CITY_FRAMES[location]
    origin = np.asarray(origin, dtype=np.float64)
    ids = _Ids()
    nx, ny = config.grid_nodes_x, config.grid_nodes_y
    # --- nodes and edges of a jittered grid
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64) * config.block_length_m
    nodes += rng.uniform(-config.jitter_m, config.jitter_m, nodes.shape)
    nodes += origin
    idx = lambda i, j: i * ny + j  # noqa: E731
    edges = []
    for i in range(nx):
        for j in range(ny):
            if i + 1 < nx:
                edges.append((idx(i, j), idx(i + 1, j)))
            if j + 1 < ny:
                edges.append((idx(i, j), idx(i, j + 1)))
    keep = _prune_edges(len(nodes), edges, config.edge_removal_probability, rng)
    edges = [e for e, k in zip(edges, keep) if k]
    n_nodes = len(nodes)
    # --- per edge: lanes per direction, bend, lane width
    probs = np.asarray(config.lanes_per_direction_probs) / np.sum(config.lanes_per_direction_probs)
    edge_info = []
    for (a, b) in edges:
        n_lanes = int(rng.choice(len(probs), p=probs)) + 1
        bend = np.deg2rad(rng.uniform(-config.max_bend_deg, config.max_bend_deg)) \
            if rng.random() < config.curved_road_probability else 0.0
        width = config.lane_width_m + rng.uniform(-config.lane_width_jitter_m, config.lane_width_jitter_m)
        edge_info.append({"a": a, "b": b, "n": n_lanes, "bend": bend, "w": width})
    # node radius from the widest arm
    radius = np.full(n_nodes, 0.0)
    arms: dict[int, list[tuple[int, str]]] = {i: [] for i in range(n_nodes)}
    for k, e in enumerate(edge_info):
        half = e["n"] * e["w"] + 0.5 * config.median_width_m
        radius[e["a"]] = max(radius[e["a"]], half)
        radius[e["b"]] = max(radius[e["b"]], half)
        arms[e["a"]].append((k, "a"))
        arms[e["b"]].append((k, "b"))
    radius += config.junction_margin_m + config.shoulder_width_m

    lanes: dict[int, Lane] = {}
    roadblocks: dict[int, Roadblock] = {}
    boundaries: dict[int, LineString] = {}
    kerbs = []
    walkways: dict[int, Polygon] = {}
    walk_paths = []
    crosswalks: dict[int, Crosswalk] = {}
    carparks: dict[int, tuple[Polygon, float]] = {}
    parking_slots = []
    # arm ends: node -> list of dict(in_rb, out_rb, direction (pointing out of node), end points)
    node_arms: dict[int, list[dict]] = {i: [] for i in range(n_nodes)}
    speed_for = {1: 11.176, 2: 13.4112, 3: 15.6464}

    for k, e in enumerate(edge_info):
        pa, pb = nodes[e["a"]], nodes[e["b"]]
        ang = np.arctan2(*(pb - pa)[::-1])
        # roads leave junctions along the node-to-node chord (so opposite arms line up and "straight" through
        # a junction is straight) and curved roads bow away from it in between: a lateral offset
        # amp * sin^2(pi u) along the chord, whose steepest heading change is the bend angle
        ua, ub = _unit(ang), _unit(ang + np.pi)
        p0, p3 = pa + radius[e["a"]] * ua, pb + radius[e["b"]] * ub
        chord = p3 - p0
        length = float(np.linalg.norm(chord))
        amp = length * np.tan(e["bend"]) / np.pi
        u = np.linspace(0.0, 1.0, 400)[:, None]
        raw = p0 + u * chord + amp * np.sin(np.pi * u) ** 2 * (np.array([-chord[1], chord[0]]) / length)
        center = resample_polyline(raw, config.sample_spacing_m)
        s, hdg, _ = polyline_frame(center)
        n, w = e["n"], e["w"]
        mid = 0.5 * config.median_width_m
        speed = speed_for[n]
        rb_f, rb_b = ids("roadblock"), ids("roadblock")
        fwd, bwd = [], []
        for direction, rb, out in (("f", rb_f, fwd), ("b", rb_b, bwd)):
            for i in range(n):
                off = -(mid + (i + 0.5) * w) if direction == "f" else mid + (i + 0.5) * w
                xy = offset_polyline(center, hdg, off)
                if direction == "b":
                    xy = xy[::-1]
                ls, lh, lk = polyline_frame(xy)
                fid = ids("lane")
                lane = Lane(fid=fid, kind="lane", xy=xy, s=ls, heading=lh, curvature=lk, width_m=w,
                            speed_limit_mps=speed, group_fid=rb, lane_index=i, edge=k,
                            left_extent_m=mid if i == 0 else 0.0)
                lb, rbd = ids("boundary"), ids("boundary")
                boundaries[lb] = LineString(offset_polyline(xy, lh, 0.5 * w + lane.left_extent_m))
                boundaries[rbd] = LineString(offset_polyline(xy, lh, -0.5 * w))
                lane.left_boundary_fid, lane.right_boundary_fid = lb, rbd
                lanes[fid] = lane
                out.append(fid)
        for group in (fwd, bwd):
            for i, f in enumerate(group):
                lanes[f].left_fid = group[i - 1] if i > 0 else None
                lanes[f].right_fid = group[i + 1] if i + 1 < len(group) else None
        lanes[fwd[0]].oncoming_fid = bwd[0]
        lanes[bwd[0]].oncoming_fid = fwd[0]
        for rb, group in ((rb_f, fwd), (rb_b, bwd)):
            # the roadblock (lane group) is the paved road of its direction, kerb to centre line: its lanes
            # (the innermost with its half of the median) and the shoulder beside the rightmost one (as
            # nuPlan's lane groups reach the road edge)
            last = lanes[group[-1]]
            shoulder = Polygon(np.concatenate([offset_polyline(last.xy, last.heading, -0.5 * last.width_m + 0.05),
                                               offset_polyline(last.xy, last.heading, -0.5 * last.width_m
                                                               - config.shoulder_width_m)[::-1]]))
            poly = shapely.union_all([lanes[f].polygon() for f in group] + [shoulder.buffer(0)])
            poly = poly.buffer(0.01).buffer(-0.01)
            if poly.geom_type != "Polygon":
                poly = poly.convex_hull
            lb, rbd = ids("boundary"), ids("boundary")
            boundaries[lb] = boundaries[lanes[group[0]].left_boundary_fid]
            boundaries[rbd] = boundaries[lanes[group[-1]].right_boundary_fid]
            roadblocks[rb] = Roadblock(fid=rb, kind="roadblock", lane_fids=list(group), polygon=poly,
                                       left_boundary_fid=lb, right_boundary_fid=rbd)
        # kerbs / walkways / shoulders on both sides
        for side in (-1.0, 1.0):
            kerb_off = side * (mid + n * w + config.shoulder_width_m)
            kerb = offset_polyline(center, hdg, kerb_off)
            kerb_c = kerb[:: 4] if len(kerb) > 8 else kerb
            kerbs.append(np.stack([kerb_c[:-1], kerb_c[1:]], axis=1))
            outer = offset_polyline(center, hdg, kerb_off + side * config.walkway_width_m)
            walkways[ids("walkway")] = Polygon(np.concatenate([kerb, outer[::-1]])).buffer(0)
            walk_paths.append(offset_polyline(center, hdg, kerb_off + side * 0.5 * config.walkway_width_m))
            # parking slots on the shoulder, every ~7 m on some stretches
            if rng.random() < 0.5 and s[-1] > 40:
                park_off = side * (mid + n * w + 0.5 * config.shoulder_width_m + 0.1)
                s_slots = np.arange(rng.uniform(8, 20), s[-1] - 8, 7.0)
                take = rng.random(len(s_slots)) < 0.35
                take &= (s_slots >= config.parking_clear_m) & (s_slots <= s[-1] - config.parking_clear_m)
                for sv in s_slots[take]:
                    j = int(np.searchsorted(s, sv))
                    j = min(j, len(s) - 1)
                    pos = offset_polyline(center[j:j + 1], hdg[j:j + 1], park_off)[0]
                    h = hdg[j] if side < 0 else hdg[j] + np.pi
                    parking_slots.append([pos[0], pos[1], h])
            if rng.random() < config.carpark_probability and s[-1] > 70:
                j0, j1 = int(len(s) * 0.3), int(len(s) * 0.7)
                inner = offset_polyline(center[j0:j1], hdg[j0:j1], kerb_off + side * (config.walkway_width_m + 1))
                far = offset_polyline(center[j0:j1], hdg[j0:j1], kerb_off + side * (config.walkway_width_m + 21))
                cp = Polygon(np.concatenate([inner, far[::-1]])).buffer(0)
                carparks[ids("carpark")] = (cp, float(hdg[(j0 + j1) // 2]))
                for row in (6.0, 15.0):
                    pts = offset_polyline(center[j0 + 3:j1 - 3:3], hdg[j0 + 3:j1 - 3:3],
                                          kerb_off + side * (config.walkway_width_m + 1 + row))
                    for p, hh in zip(pts, hdg[j0 + 3:j1 - 3:3]):
                        if rng.random() < 0.6:
                            parking_slots.append([p[0], p[1], hh + np.pi / 2])
        # mid-block crosswalk
        if rng.random() < config.crosswalk_probability and s[-1] > 60:
            sc = s[-1] * rng.uniform(0.35, 0.65)
            j = int(np.searchsorted(s, sc))
            half_road = mid + n * w + config.shoulder_width_m
            c0, h0 = center[j], hdg[j]
            t, nn = _unit(h0), _unit(h0 + np.pi / 2)
            hw = 0.5 * config.crosswalk_width_m
            poly = Polygon([c0 - hw * t - half_road * nn, c0 + hw * t - half_road * nn,
                            c0 + hw * t + half_road * nn, c0 - hw * t + half_road * nn])
            cw = Crosswalk(fid=ids("crosswalk"), polygon=poly, a=c0 - (half_road + 1.5) * nn,
                           b=c0 + (half_road + 1.5) * nn)
            for f in fwd + bwd:
                ln = lanes[f]
                ss = _project_s(ln, c0)
                ln.crosswalks.append((ss - hw, ss + hw, cw.fid))
                cw.lane_fids.append(f)
            crosswalks[cw.fid] = cw
        # arms at the two nodes: at node a the road leaves (fwd out, bwd in); at node b fwd in, bwd out
        node_arms[e["a"]].append({"dir": ua, "in": rb_b, "out": rb_f, "edge": k})
        node_arms[e["b"]].append({"dir": ub, "in": rb_f, "out": rb_b, "edge": k})

    intersections: dict[int, Intersection] = {}
    stops: dict[int, tuple[Polygon, int, int]] = {}
    for node in range(n_nodes):
        _build_junction(node, nodes[node], node_arms[node], lanes, roadblocks, intersections, stops,
                        boundaries, config, ids, rng)
    for ln in lanes.values():
        for succ in ln.successors:
            lanes[succ].predecessors.append(ln.fid)
    kerb_arr = np.concatenate(kerbs, axis=0) if kerbs else np.zeros((0, 2, 2))
    return RoadNetwork(location=location, epsg=epsg, origin=origin, config=config, lanes=lanes,
                       roadblocks=roadblocks, intersections=intersections, boundaries=boundaries, stops=stops,
                       crosswalks=crosswalks, walkways=walkways, carparks=carparks, kerbs=kerb_arr,
                       parking_slots=np.asarray(parking_slots, dtype=np.float64).reshape(-1, 3),
                       walk_paths=walk_paths)


def _project_s(lane: Lane, p: np.ndarray) -> float:
    d = np.hypot(*(lane.xy - p).T)
    return float(lane.s[int(np.argmin(d))])


def _prune_edges(n_nodes: int, edges: list[tuple[int, int]], p: float, rng: np.random.Generator) -> list[bool]:
    """Randomly drop edges while every node keeps degree >= 2 and the graph stays connected."""
    keep = [True] * len(edges)
    order = rng.permutation(len(edges))
    for k in order:
        if rng.random() >= p:
            continue
        keep[k] = False
        deg = np.zeros(n_nodes, int)
        adj: dict[int, list[int]] = {i: [] for i in range(n_nodes)}
        for (a, b), kp in zip(edges, keep):
            if kp:
                deg[a] += 1
                deg[b] += 1
                adj[a].append(b)
                adj[b].append(a)
        seen, stack = {0}, [0]
        while stack:
            for m in adj[stack.pop()]:
                if m not in seen:
                    seen.add(m)
                    stack.append(m)
        if deg.min() < 2 or len(seen) < n_nodes:
            keep[k] = True
    return keep


def _turn_kind(h_in: float, h_out: float) -> str:
    d = float(np.arctan2(np.sin(h_out - h_in), np.cos(h_out - h_in)))
    if abs(d) < np.deg2rad(35):
        return "straight"
    return "left" if d > 0 else "right"


def _build_junction(node, center, arms, lanes, roadblocks, intersections, stops, boundaries, config, ids, rng):
    """Lane connectors, roadblock connectors, the intersection polygon and signals of one junction."""
    inter_fid = ids("intersection")
    lit = len(arms) >= 3
    connectors: list[int] = []
    conn_arm: dict[int, int] = {}
    pieces = []
    group, oncoming = _phase_groups(arms)
    for arm_idx, arm in enumerate(arms):
        in_rb = roadblocks[arm["in"]]
        n_in = len(in_rb.lane_fids)
        options: dict[str, list[tuple[int, dict]]] = {"straight": [], "left": [], "right": []}
        for other in arms:
            if other is arm:
                continue
            out_rb = roadblocks[other["out"]]
            h_in = lanes[in_rb.lane_fids[0]].heading[-1]
            h_out = lanes[out_rb.lane_fids[0]].heading[0]
            options[_turn_kind(h_in, h_out)].append((other["out"], other))
        pairs: dict[int, list[tuple[int, int, str]]] = {}  # out_rb -> [(in lane, out lane, turn)]
        covered = set()
        for turn, opts in options.items():
            for out_rb_fid, _ in opts:
                out_lanes = roadblocks[out_rb_fid].lane_fids
                n_out = len(out_lanes)
                if turn == "straight":
                    plist = [(in_rb.lane_fids[i], out_lanes[min(i, n_out - 1)]) for i in range(n_in)]
                elif turn == "left":
                    plist = [(in_rb.lane_fids[0], out_lanes[0])]
                else:
                    plist = [(in_rb.lane_fids[-1], out_lanes[-1])]
                for a, b in plist:
                    pairs.setdefault(out_rb_fid, []).append((a, b, turn))
                    covered.add(a)
        # every incoming lane gets at least one connector
        for i, lf in enumerate(in_rb.lane_fids):
            if lf in covered:
                continue
            pref = ["straight", "left", "right"] if i < n_in / 2 else ["straight", "right", "left"]
            for turn in pref:
                if options[turn]:
                    out_rb_fid = options[turn][0][0]
                    out_lanes = roadblocks[out_rb_fid].lane_fids
                    pairs.setdefault(out_rb_fid, []).append((lf, out_lanes[min(i, len(out_lanes) - 1)], turn))
                    break
        stop_for_lane: dict[int, int] = {}
        for out_rb_fid, plist in pairs.items():
            rbc = ids("roadblock_connector")
            fids = []
            for a, b, turn in plist:
                la, lb = lanes[a], lanes[b]
                p0, p3 = la.xy[-1], lb.xy[0]
                h0, h3 = la.heading[-1], lb.heading[0]
                dist = np.linalg.norm(p3 - p0)
                k = dist * (0.42 if turn != "straight" else 0.35)  # 0.42: curvature builds up from the ends
                raw = cubic_bezier(p0, p0 + k * _unit(h0), p3 - k * _unit(h3), p3, 200)
                xy = resample_polyline(raw, 0.5)
                cs, ch, ck = polyline_frame(xy)
                cfid = ids("connector")
                speed = min(la.speed_limit_mps, lb.speed_limit_mps)
                conn = Lane(fid=cfid, kind="connector", xy=xy, s=cs, heading=ch, curvature=ck,
                            width_m=la.width_m, speed_limit_mps=speed, group_fid=rbc,
                            successors=[b], intersection_fid=inter_fid, turn=turn, lit=lit, phase=group[arm_idx])
                lbd, rbd = ids("boundary"), ids("boundary")
                boundaries[lbd] = LineString(offset_polyline(xy, ch, 0.5 * conn.width_m))
                boundaries[rbd] = LineString(offset_polyline(xy, ch, -0.5 * conn.width_m))
                conn.left_boundary_fid, conn.right_boundary_fid = lbd, rbd
                if lit:
                    if a not in stop_for_lane:
                        sfid = ids("stop")
                        end_xy, end_h = la.xy[-1], la.heading[-1]
                        t, nn = _unit(end_h), _unit(end_h + np.pi / 2)
                        hw, dp = 0.5 * la.width_m, config.stop_polygon_depth_m
                        stops[sfid] = (Polygon([end_xy - dp * t - hw * nn, end_xy - hw * nn, end_xy + hw * nn,
                                                end_xy - dp * t + hw * nn]), a, 0)
                        stop_for_lane[a] = sfid
                    conn.stop_fid = stop_for_lane[a]
                lanes[cfid] = conn
                conn_arm[cfid] = arm_idx
                la.successors.append(cfid)
                fids.append(cfid)
                connectors.append(cfid)
                pieces.append(conn.polygon())
            rb_poly = shapely.union_all([lanes[f].polygon() for f in fids]).convex_hull
            roadblocks[rbc] = Roadblock(fid=rbc, kind="roadblock_connector", lane_fids=fids,
                                        from_fid=arm["in"], to_fid=out_rb_fid, intersection_fid=inter_fid,
                                        polygon=rb_poly)
        # the arm's cross-section at the junction (for the intersection polygon)
        for rb_fid, end in ((arm["in"], -1), (arm["out"], 0)):
            for lf in roadblocks[rb_fid].lane_fids:
                ln = lanes[lf]
                pieces.append(shapely.Point(ln.xy[end]).buffer(0.5 * ln.width_m))
    # permissive left turns yield to the oncoming approach (its lanes and its straight/right connectors)
    for cfid in connectors:
        conn = lanes[cfid]
        opp = oncoming[conn_arm[cfid]]
        if conn.turn != "left" or opp < 0:
            continue
        opp_lanes = roadblocks[arms[opp]["in"]].lane_fids
        conn.yield_to = tuple(list(opp_lanes) + [c for lf in opp_lanes for c in lanes[lf].successors
                                                 if lanes[c].turn != "left"])
    # the junction's paved area reaches the kerbs: the connectors' hull widened by most of the shoulder,
    # plus each arm's mouth (its first / last `junction_mouth_m` of lanes out to the same shoulder width), so
    # that a slightly wide turn whose corner cuts the kerb corner at the exit still lies on paved area
    mouths = []
    for arm in arms:
        for rb_fid, first in ((arm["in"], False), (arm["out"], True)):
            for lf in roadblocks[rb_fid].lane_fids:
                ln = lanes[lf]
                keep = ln.s <= config.junction_mouth_m if first else ln.s >= ln.s[-1] - config.junction_mouth_m
                seg = ln.xy[keep]
                if len(seg) >= 2:
                    mouths.append(LineString(seg).buffer(0.5 * ln.width_m + 0.8 * config.shoulder_width_m,
                                                          cap_style="flat"))
    poly = shapely.union_all([shapely.union_all(pieces).convex_hull.buffer(0.8 * config.shoulder_width_m)]
                             + mouths)
    if poly.geom_type != "Polygon":
        poly = poly.convex_hull
    n_groups = max(group) + 1 if group else 1
    lo_hi = [config.main_green_s] + [config.side_green_s] * (n_groups - 1)
    greens = tuple(float(rng.uniform(*r)) for r in lo_hi)
    intersections[inter_fid] = Intersection(fid=inter_fid, center=np.asarray(center), polygon=poly, lit=lit,
                                            n_phases=n_groups,
                                            offset_s=float(rng.uniform(0, 1000.0)), connector_fids=connectors,
                                            green_s=greens)


def _phase_groups(arms: list[dict]) -> tuple[list[int], list[int]]:
    """Two-phase signal groups of a junction's arms and each arm's oncoming arm.

    The most nearly opposite pair of arms (the main road) is group 0, every other arm group 1; an arm's
    oncoming arm is the other arm of its group when the two point (roughly) opposite ways, else -1.
    Args:
        arms: per arm a dict with "dir" (2,), the unit direction pointing out of the junction.
    Returns:
        (group per arm, oncoming arm index per arm or -1).
    """
    n = len(arms)
    if n < 2:
        return [0] * n, [-1] * n
    d = np.array([a["dir"] for a in arms])
    dots = d @ d.T + 3.0 * np.eye(n)
    i, j = np.unravel_index(int(np.argmin(dots)), dots.shape)
    group = [1] * n
    group[i] = group[j] = 0
    oncoming = [-1] * n
    for a in range(n):
        mates = [b for b in range(n) if b != a and group[b] == group[a]]
        if mates:
            b = min(mates, key=lambda m: dots[a, m])
            if dots[a, b] < -0.6:
                oncoming[a] = b
    return group, oncoming
