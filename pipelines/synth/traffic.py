"""Traffic of the synthetic world: lane-following vehicles (IDM), parked cars, pedestrians, static objects.

What it computes: paths made of consecutive lanes and connectors, the Intelligent Driver Model
(Treiber, Hennecke and Helbing 2000) for car-following and for stopping at red lights, crosswalks and
occupied junctions, and simple pedestrian motion (crossing at mid-block crosswalks into a gap in the
traffic, walking along sidewalks), bicycles riding slowly on the shoulder beside the rightmost lane,
and permissive left turns that yield to oncoming traffic (`must_yield`). Vehicles do not change lanes.
Units: metres, seconds, radians, in the city's UTM frame. All randomness comes from the caller's
`numpy.random.Generator`.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .roads import RoadNetwork

#: Ego (nuPlan Pacifica) footprint relative to the rear axle, metres.
EGO_FRONT_M = 4.049
EGO_REAR_M = 1.127
EGO_WIDTH_M = 2.297
EGO_HEIGHT_M = 1.777
EGO_WHEELBASE_M = 3.089


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters: desired time gap, minimum gap, max acceleration, comfortable deceleration."""

    time_gap_s: float = 1.4
    min_gap_m: float = 2.5
    max_accel_mps2: float = 1.5
    comfort_decel_mps2: float = 2.0
    delta: float = 4.0


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM acceleration.

    Args:
        v: (...) own speed m/s; v0: (...) desired speed; gap: (...) bumper gap to the leader (inf = none);
        v_lead: (...) leader speed.
    Returns:
        (...) acceleration m/s^2 (unclipped).
    """
    v = np.asarray(v, dtype=np.float64)
    v0 = np.maximum(np.asarray(v0, dtype=np.float64), 0.1)
    free = 1.0 - (v / v0) ** p.delta
    s_star = p.min_gap_m + np.maximum(0.0, v * p.time_gap_s + v * (v - v_lead)
                                      / (2.0 * np.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)))
    gap = np.maximum(np.asarray(gap, dtype=np.float64), 0.1)
    inter = np.where(np.isfinite(gap), (s_star / gap) ** 2, 0.0)
    return p.max_accel_mps2 * (free - inter)


def idm_scalar(v: float, v0: float, gap: float, v_lead: float, p: IDMParams) -> float:
    """`idm_accel` for one vehicle, on Python floats (the per-agent loop's hot path)."""
    free = 1.0 - (v / max(v0, 0.1)) ** p.delta
    if gap == math.inf:
        return p.max_accel_mps2 * free
    s_star = p.min_gap_m + max(0.0, v * p.time_gap_s + v * (v - v_lead)
                               / (2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)))
    return p.max_accel_mps2 * (free - (s_star / max(gap, 0.1)) ** 2)


def draw_wander(rng: np.random.Generator, amplitude_m: tuple[float, float], wavelength_m: tuple[float, float]
                ) -> tuple[float, ...]:
    """Parameters (a1, k1, p1, a2, k2, p2) of a smooth bounded lateral wander a1 sin(k1 s + p1) + a2 sin(k2 s + p2);
    |wander| <= a_max + a_max / 2, its slope <= 2 pi a / wavelength (a few hundredths of a radian)."""
    a1 = float(rng.uniform(*amplitude_m))
    a2 = 0.5 * float(rng.uniform(*amplitude_m))
    k1, k2 = (2.0 * np.pi / float(rng.uniform(*wavelength_m)) for _ in range(2))
    p1, p2 = (float(rng.uniform(0.0, 2.0 * np.pi)) for _ in range(2))
    return a1, k1, p1, a2, k2, p2


def wander_at(w: tuple[float, ...], s: float) -> tuple[float, float]:
    """(lateral offset m, its derivative d/ds) of the wander `w` (from `draw_wander`) at distance s."""
    a1, k1, p1, a2, k2, p2 = w
    return (a1 * math.sin(k1 * s + p1) + a2 * math.sin(k2 * s + p2),
            a1 * k1 * math.cos(k1 * s + p1) + a2 * k2 * math.cos(k2 * s + p2))


class LanePath:
    """Consecutive lanes/connectors as one polyline with arc length.

    Attributes:
        fids: lane fids in order; starts: (L,) arc length where each begins; xy (M, 2); s (M,);
        heading (M,); curvature (M,); speed (M,) speed limit at each point; lane_idx (M,) index into fids.
    """

    def __init__(self, net: RoadNetwork, fids: list[int]):
        self.net = net
        self.fids: list[int] = []
        self._xy, self._h, self._k, self._v, self._li, self._s = [], [], [], [], [], []
        self.starts: list[float] = []
        self.length = 0.0
        for f in fids:
            self.append(f)

    def append(self, fid: int) -> None:
        ln = self.net.lanes[fid]
        start = self.length
        sl = slice(1, None) if self.fids else slice(None)
        self.starts.append(start)
        self.fids.append(fid)
        self._xy.append(ln.xy[sl])
        self._h.append(ln.heading[sl])
        self._k.append(ln.curvature[sl])
        self._v.append(np.full(len(ln.s[sl]), ln.speed_limit_mps))
        self._li.append(np.full(len(ln.s[sl]), len(self.fids) - 1))
        self._s.append(ln.s[sl] + start)
        self.length = start + ln.length
        self._dirty = True

    def _pack(self) -> None:
        if self._dirty:
            self.xy = np.concatenate(self._xy)
            self.heading = np.unwrap(np.concatenate(self._h))
            self.curvature = np.concatenate(self._k)
            self.speed = np.concatenate(self._v)
            self.lane_idx = np.concatenate(self._li)
            self.s = np.concatenate(self._s)
            self._s_list = self.s.tolist()
            self._xy_list = self.xy.tolist()
            self._h_list = self.heading.tolist()
            self._dirty = False

    def arrays(self) -> "LanePath":
        self._pack()
        return self

    def pose_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length s (clamped to the path)."""
        self._pack()
        sl, xy, hl = self._s_list, self._xy_list, self._h_list
        s = min(max(s, 0.0), self.length)
        i = bisect.bisect_right(sl, s) - 1
        i = min(max(i, 0), len(sl) - 2)
        t = (s - sl[i]) / max(sl[i + 1] - sl[i], 1e-9)
        x = xy[i][0] + t * (xy[i + 1][0] - xy[i][0])
        y = xy[i][1] + t * (xy[i + 1][1] - xy[i][1])
        h = hl[i] + t * (hl[i + 1] - hl[i])
        return x, y, h

    def index_at(self, s: float) -> int:
        """Index of the first path point at or after arc length s (clamped)."""
        self._pack()
        return min(bisect.bisect_left(self._s_list, s), len(self._s_list) - 1)

    def lane_at(self, s: float) -> tuple[int, int, float]:
        """(index into fids, lane fid, arc length within that lane) at path arc length s."""
        k = bisect.bisect_right(self.starts, s) - 1
        k = min(max(k, 0), len(self.fids) - 1)
        return k, self.fids[k], s - self.starts[k]

    def project(self, p: np.ndarray, s_hint: float, window_m: float = 15.0) -> tuple[float, float]:
        """(arc length, signed lateral offset) of point p, searched near s_hint."""
        self._pack()
        lo = int(np.searchsorted(self.s, s_hint - window_m))
        hi = int(np.searchsorted(self.s, s_hint + window_m)) + 1
        lo, hi = max(lo, 0), min(max(hi, lo + 2), len(self.s))
        a, b = self.xy[lo:hi - 1], self.xy[lo + 1:hi]
        d = b - a
        seg2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
        t = np.clip(np.einsum("ij,ij->i", p - a, d) / seg2, 0.0, 1.0)
        q = a + t[:, None] * d
        dist2 = np.einsum("ij,ij->i", p - q, p - q)
        j = int(np.argmin(dist2))
        s = self.s[lo + j] + t[j] * np.sqrt(seg2[j])
        cross = d[j, 0] * (p[1] - a[j, 1]) - d[j, 1] * (p[0] - a[j, 0])
        return float(s), float(np.sign(cross) * np.sqrt(dist2[j]))


def random_lane_walk(net: RoadNetwork, start_fid: int, length_m: float, rng: np.random.Generator,
                     avoid: set[int] = frozenset(), avoid_turns: tuple[str, ...] = ()) -> list[int]:
    """A random sequence of lanes/connectors from `start_fid` of at least `length_m` (or until a dead end);
    `avoid_turns`: connector turns ("left", "right") taken only where no other way exists (bicycles at the
    road edge avoid left turns; trucks, whose box would sweep the neighbouring lanes in a turn, avoid both)."""
    fids, total = [start_fid], net.lanes[start_fid].length
    while total < length_m:
        succ = [f for f in net.lanes[fids[-1]].successors
                if f not in avoid and not any(g in avoid for g in net.lanes[f].successors)]
        if avoid_turns and any(net.lanes[f].turn not in avoid_turns for f in succ):
            succ = [f for f in succ if net.lanes[f].turn not in avoid_turns]
        if not succ:
            break
        f = succ[int(rng.integers(len(succ)))]
        fids.append(f)
        total += net.lanes[f].length
    return fids


@dataclass
class Agent:
    """One non-ego object. kind: "vehicle" (moving or parked), "pedestrian", or a static name."""

    ident: int
    name: str
    size: np.ndarray                  # (3,) length, width, height
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    v: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    active: bool = True
    path: LanePath | None = None      # moving vehicles
    s: float = 0.0
    a: float = 0.0
    v0: float = 10.0
    walk: np.ndarray | None = None     # pedestrians: (M, 2) polyline to walk
    walk_s: float = 0.0
    walk_len: float = 0.0
    start_t: float = 0.0               # pedestrians: time they start moving
    crosswalk: int | None = None
    committed: set[int] = field(default_factory=set)  # connectors this vehicle committed to enter
    v0_cache: tuple[int, float] | None = None
    walk_cache: tuple[np.ndarray, np.ndarray] | None = None
    lateral_m: float = 0.0             # path followers: offset from the lane centre (bicycles: the road edge)
    wander: tuple[float, ...] | None = None  # path followers: smooth lateral wander (`draw_wander`)

    def path_pose(self, s: float) -> tuple[float, float, float]:
        """(x, y, yaw) at path arc length s, shifted by `lateral_m` plus the wander to the left of the lane
        centre; the yaw follows the shifted path (heading + atan of the wander's slope)."""
        x, y, h = self.path.pose_at(s)
        d = self.lateral_m
        h_out = h
        if self.wander is not None:
            dw, slope = wander_at(self.wander, s)
            d += dw
            h_out = h + math.atan(slope)
        if d:
            x, y = x - d * math.sin(h), y + d * math.cos(h)
        return x, y, h_out


def place_on_walk(agent: Agent) -> None:
    """Update a pedestrian's pose from its walk polyline and arc length."""
    w = agent.walk
    if agent.walk_cache is None:
        seg = np.hypot(*np.diff(w, axis=0).T)
        agent.walk_cache = (seg, np.concatenate([[0.0], np.cumsum(seg)]))
    seg, cs = agent.walk_cache
    s = min(agent.walk_s, cs[-1])
    i = min(int(np.searchsorted(cs, s, side="right")) - 1, len(w) - 2)
    t = (s - cs[i]) / max(seg[i], 1e-9)
    p = w[i] + t * (w[i + 1] - w[i])
    h = float(np.arctan2(*(w[i + 1] - w[i])[::-1]))
    agent.x, agent.y, agent.yaw = float(p[0]), float(p[1]), h


class Occupancy:
    """Who is on which lane: lane fid -> list of (s within lane, speed, length, agent id)."""

    def __init__(self) -> None:
        self.by_lane: dict[int, list[tuple[float, float, float, int]]] = {}
        self.next_fid: dict[int, int] = {}    # agent id -> fid of the next connector (agents on lanes)
        self.left_committed: set[int] = set()  # ids on lanes committed to the permissive left turn next

    def add(self, fid: int, s: float, v: float, length: float, ident: int) -> None:
        self.by_lane.setdefault(fid, []).append((s, v, length, ident))


def crosswalk_people(net: RoadNetwork, agents: list["Agent"]) -> dict[int, list[tuple[float, float]]]:
    """People on crosswalks: crosswalk fid -> [(position along the crossing m, speed along it m/s)], the
    crossing axis running from the crosswalk's end `a` to its end `b`."""
    out: dict[int, list[tuple[float, float]]] = {}
    for a in agents:
        if a.name != "pedestrian" or a.crosswalk is None or not a.active:
            continue
        cw = net.crosswalks[a.crosswalk]
        axis = (cw.b - cw.a) / np.linalg.norm(cw.b - cw.a)
        out.setdefault(cw.fid, []).append((float((a.x - cw.a[0]) * axis[0] + (a.y - cw.a[1]) * axis[1]),
                                           float(a.vx * axis[0] + a.vy * axis[1])))
    return out


def crosswalk_blocked(net: RoadNetwork, lane_fid: int, cw_fid: int, people: dict[int, list[tuple[float, float]]],
                      margin_m: float = 1.0, horizon_s: float = 2.5) -> bool:
    """True if someone on crosswalk `cw_fid` is in lane `lane_fid`'s part of it (its width plus `margin_m`),
    or walks towards that part and reaches it within `horizon_s`."""
    if cw_fid not in people:
        return False
    cache = net.__dict__.setdefault("_crosswalk_lane_u", {})
    key = (lane_fid, cw_fid)
    if key not in cache:
        ln, cw = net.lanes[lane_fid], net.crosswalks[cw_fid]
        c0 = next(c[0] for c in ln.crosswalks if c[2] == cw_fid)
        p = ln.xy[min(int(np.searchsorted(ln.s, c0)), len(ln.s) - 1)]
        axis = (cw.b - cw.a) / np.linalg.norm(cw.b - cw.a)
        cache[key] = float((p - cw.a) @ axis)
    u_lane = cache[key]
    half = 0.5 * net.lanes[lane_fid].width_m + margin_m
    for u, du in people[cw_fid]:
        off = u_lane - u
        if abs(off) < half or (off * du > 0 and abs(off) - half < horizon_s * abs(du)):
            return True
    return False


def time_to_cover(distance_m: float, v: float, accel_mps2: float = 1.4, v_max: float = 15.0) -> float:
    """Seconds to drive `distance_m` from speed v, accelerating at `accel_mps2` up to `v_max`."""
    if distance_m <= 0:
        return 0.0
    v = min(v, v_max)
    d_acc = max(v_max * v_max - v * v, 0.0) / (2.0 * accel_mps2)
    if distance_m <= d_acc:
        return (-v + math.sqrt(v * v + 2.0 * accel_mps2 * distance_m)) / accel_mps2
    return (v_max - v) / accel_mps2 + (distance_m - d_acc) / v_max


def leader_envelope(dx: np.ndarray, v_lead: float, accel_mps2: float, v_min_mps: float = 1.5) -> np.ndarray:
    """(n,) speed caps (m/s) that a vehicle ahead sets at distances dx (n,) m from the follower: its speed
    (at least v_min_mps) gathering `accel_mps2` over the distance, v = sqrt(v_lead^2 + 2 a dx)."""
    v0 = max(v_lead, v_min_mps)
    return np.sqrt(v0 * v0 + 2.0 * accel_mps2 * np.maximum(np.asarray(dx, np.float64), 0.0))


def time_to_clear(x: np.ndarray, v_cap: np.ndarray, v: float, accel_mps2: float, decel_mps2: float) -> float:
    """Seconds to drive from x[0] to x[-1] starting at speed v, as fast as the speed caps allow.

    Args:
        x: (n,) increasing arc lengths (m), n >= 2; v_cap: (n,) the speed allowed at each (m/s: the lane's
            limit, a curve's speed); accel_mps2 / decel_mps2: the acceleration and the braking that connect
            speeds between points (a speed above the braking envelope at x[0] is braked down to it).
    The speed profile is the largest one under the caps that accelerates / brakes no harder than that:
    b_i = min over j >= i of cap_j^2 + 2 d (x_j - x_i) (braking in time for every cap ahead), then
    v(x_i)^2 = min(min over j <= i of b_j + 2 a (x_i - x_j), v^2 + 2 a (x_i - x_0)).
    """
    x, v_cap = np.asarray(x, np.float64), np.maximum(np.asarray(v_cap, np.float64), 1e-3)
    dx = x[:, None] - x[None, :]  # (n, n): x_i - x_j
    back = np.min(np.where(dx <= 0.0, v_cap[None, :] ** 2 - 2.0 * decel_mps2 * dx, np.inf), axis=1)
    fwd = np.min(np.where(dx >= 0.0, back[None, :] + 2.0 * accel_mps2 * dx, np.inf), axis=1)
    speed = np.sqrt(np.minimum(fwd, v * v + 2.0 * accel_mps2 * (x - x[0])))
    # exact for piecewise constant acceleration: each step covered at its mean speed
    mean = 0.5 * (speed[1:] + speed[:-1])
    return float(np.sum(np.diff(x) / np.maximum(mean, 1e-3)))


def exit_blocked(net: RoadNetwork, connector_fid: int, own_len: float, occ: Occupancy, ident: int) -> bool:
    """"Don't block the box": True if the lane after a connector has no room for this vehicle."""
    nxt = net.lanes[connector_fid].successors[0]
    for so, vo, lo, io in occ.by_lane.get(nxt, ()):
        if io != ident and so - 0.5 * lo < own_len + 3.0 and vo < 3.0:
            return True
    return False


def must_yield(net: RoadNetwork, connector_fid: int, occ: Occupancy, ident: int, gap_s: float = 5.0) -> bool:
    """Permissive left turn: True while oncoming traffic (in the junction, or reaching its stop line within
    `gap_s`, or waiting at it to go straight/right) has the right of way over connector `connector_fid`.
    Traffic in the junction counts until its rear has passed the conflict (`yield_clear_s`): a car that has
    crossed the turn's path is going away from it."""
    for fid in net.lanes[connector_fid].yield_to:
        lane = net.lanes[fid]
        for so, vo, lo, io in occ.by_lane.get(fid, ()):
            if io == ident:
                continue
            if lane.kind == "connector":
                if so - 0.5 * lo < yield_clear_s(net, connector_fid, fid):
                    return True
                continue
            if io in occ.next_fid and net.lanes[occ.next_fid[io]].turn == "left":
                continue  # opposing left turns pass each other
            dist = lane.length - so - 0.5 * lo
            # waiting at the line (which lit approaches set back LIT_STOP_SETBACK_M) or coming within gap_s
            if dist < 10.0 or (vo > 0.5 and dist < 4.0 + vo * gap_s):
                return True
    return False


#: a permissive left turn and a connector it yields to conflict where their centre lines come this close
LEFT_CONFLICT_M = 3.0
#: traffic that a started left turn crosses reaches its stop line no sooner than this long after the
#: turner has cleared the conflict (`left_turn_clear_s`)
LEFT_TURN_AFTER_S = 1.5


def _last_near_s(a, b) -> float | None:
    """Arc length along lane `a` of its centre line's last point within LEFT_CONFLICT_M of lane `b`'s, None
    if they never come that close (a permissive left turn and a connector it yields to: where the conflict
    ends along either)."""
    d = np.linalg.norm(a.xy[:, None, :] - b.xy[None, :, :], axis=-1).min(axis=1)  # (points of a,)
    near = np.nonzero(d < LEFT_CONFLICT_M)[0]
    return float(a.s[near[-1]]) if len(near) else None


def yield_clear_s(net: RoadNetwork, left_fid: int, connector_fid: int) -> float:
    """Arc length along connector `connector_fid` (one that the permissive left turn `left_fid` yields to)
    past which an occupant's rear is clear of the turn: its centre line's last point within LEFT_CONFLICT_M of
    the turn's; its length if they never come that close (a right turn into the lane beside the turn's exit
    lane: both turning at once, NAVSIM's re-simulation of either swings out into the other; cached per
    network)."""
    cache = net.__dict__.setdefault("_yield_clear_s", {})
    key = (left_fid, connector_fid)
    if key not in cache:
        ln = net.lanes[connector_fid]
        s_end = _last_near_s(ln, net.lanes[left_fid])
        cache[key] = float(ln.length) if s_end is None else s_end
    return cache[key]


def crossing_lefts(net: RoadNetwork, connector_fid: int) -> tuple[tuple[int, float], ...]:
    """The permissive left turns that cross (or merge into) connector `connector_fid`, the opposite
    approach's turns that yield to it: ((left connector fid, arc length along it past which its occupant
    is clear of `connector_fid`), ...). A left turner that has entered its connector has committed; the
    traffic it yielded to then waits for it (cached per network)."""
    cache = net.__dict__.setdefault("_crossing_lefts", {})
    if connector_fid not in cache:
        ln = net.lanes[connector_fid]
        out = []
        for lf, left in net.lanes.items():
            if left.turn != "left" or connector_fid not in left.yield_to:
                continue
            s_end = _last_near_s(left, ln)
            if s_end is not None:
                out.append((lf, s_end))
        cache[connector_fid] = tuple(out)
    return cache[connector_fid]


def left_turn_clear_s(net: RoadNetwork, connector_fid: int, occ: Occupancy, ident: int) -> float:
    """Seconds until every vehicle making a permissive left turn across connector `connector_fid`
    (`crossing_lefts`) that has started it is clear of it (its rear past the conflict's end), at its
    current speed but at least 2 m/s; 0 if there is none. Started: on the left connector, or on the lane
    before it and committed to it (`Occupancy.left_committed`: a left turn is committed to at its stop line)."""
    t = 0.0
    for lf, s_end in crossing_lefts(net, connector_fid):
        for so, vo, lo, io in occ.by_lane.get(lf, ()):
            if io != ident and so - 0.5 * lo < s_end:
                t = max(t, (s_end - so + 0.5 * lo) / max(vo, 2.0))
        for pf in net.lanes[lf].predecessors:
            length = net.lanes[pf].length
            for so, vo, lo, io in occ.by_lane.get(pf, ()):
                if io != ident and io in occ.left_committed:
                    t = max(t, (length - so + s_end + 0.5 * lo) / max(vo, 2.0))
    return t


def left_turn_first(net: RoadNetwork, connector_fid: int, occ: Occupancy, ident: int, v: float, to_line_m: float,
                    after_s: float = LEFT_TURN_AFTER_S) -> bool:
    """A left turner across connector `connector_fid` has started (`left_turn_clear_s`) and is not clear of
    it `after_s` before vehicle `ident`, to_line_m short of its stop line at v m/s (at least 1), would reach
    the line: that vehicle waits."""
    t_left = left_turn_clear_s(net, connector_fid, occ, ident)
    return t_left > 0.0 and t_left + after_s > to_line_m / max(v, 1.0)


#: a vehicle that has turned off onto another connector from the same lane is in the way of those behind
#: until its rear is this far into that connector (where the two connectors have come apart)
DIVERGE_CLEAR_M = 6.0


def _lanes_ahead(path: LanePath, s: float, horizon_m: float) -> Iterator[tuple[float, int]]:
    """(start arc length, fid) of the lanes of `path`, from the one at arc length s on, while they start
    within horizon_m of s."""
    k0, _, _ = path.lane_at(s)
    for k in range(k0, len(path.fids)):
        if path.starts[k] - s > horizon_m:
            return
        yield path.starts[k], path.fids[k]


def lane_leader(net: RoadNetwork, path: LanePath, s: float, own_len: float, ident: int, occ: Occupancy,
                horizon_m: float = 60.0) -> tuple[float, float]:
    """Gap (bumper to bumper, m) and speed of the nearest occupant ahead along a lane path, or of the vehicle
    to follow at a lane drop ahead (`lane_drop_leader`) where that is nearer (inf if none)."""
    best_gap, best_v = np.inf, 0.0
    for start, fid in _lanes_ahead(path, s, horizon_m):
        lane = net.lanes[fid]
        cands = list(occ.by_lane.get(fid, ()))
        if lane.kind == "connector":
            for sib in net.lanes[lane.successors[0]].predecessors:  # merging siblings: same exit lane
                if sib != fid and sib not in lane_drop_siblings(net, fid):  # (lane drops: lane_drop_leader)
                    sl = net.lanes[sib].length
                    cands += [(lane.length - (sl - so), vo, lo, io) for so, vo, lo, io in occ.by_lane.get(sib, ())]
            for sib in net.lanes[lane.predecessors[0]].successors:  # diverging siblings: same entry lane,
                if sib != fid:  # in the way until they are clear of the shared start
                    cands += [(so, vo, lo, io) for so, vo, lo, io in occ.by_lane.get(sib, ())
                              if so - 0.5 * lo < DIVERGE_CLEAR_M]
        for so, vo, lo, io in cands:
            if io == ident:
                continue
            pos = start + so
            if pos <= s:
                continue
            gap = pos - s - 0.5 * (own_len + lo)
            if gap < best_gap:
                best_gap, best_v = gap, vo
        if best_gap < np.inf:
            break
    gap, v = lane_drop_leader(net, path, s, own_len, ident, occ, horizon_m)
    return (gap, v) if gap < best_gap else (best_gap, best_v)


#: at a lane drop, a vehicle standing (slower than this, m/s) on the lane before its connector, at its line
#: or in a queue, is not lined up with the other lane's: cars wait side by side and settle the order once
#: they move
LANE_DROP_WAITING_MPS = 1.0


def lane_drop_siblings(net: RoadNetwork, connector_fid: int) -> frozenset[int]:
    """The connectors that run into the same exit lane as `connector_fid` from another lane of the same road:
    a lane drop across a junction (two or three lanes of one road whose connectors feed one exit lane).
    Cached per network."""
    cache = net.__dict__.setdefault("_lane_drop_siblings", {})
    if connector_fid not in cache:
        ln = net.lanes[connector_fid]
        entry = net.lanes[ln.predecessors[0]]
        cache[connector_fid] = frozenset(
            sib for sib in net.lanes[ln.successors[0]].predecessors
            if sib != connector_fid and net.lanes[net.lanes[sib].predecessors[0]].group_fid == entry.group_fid
            and net.lanes[sib].predecessors[0] != entry.fid)
    return cache[connector_fid]


def lane_drop_leader(net: RoadNetwork, path: LanePath, s: float, own_len: float, ident: int, occ: Occupancy,
                     horizon_m: float = 60.0) -> tuple[float, float]:
    """Gap (bumper to bumper m; negative while the other is alongside) and speed of the vehicle to follow at
    the first lane drop ahead on `path` (within `horizon_m`); inf if none. The vehicles bound for the drop's
    other connectors, on them or moving on the lanes before them (`LANE_DROP_WAITING_MPS`), are lined up by
    their distance to the merge (the exit lane's start), and each follows the ones ahead of it (at a tie,
    within 1 um, the lower id goes first), so the merge is settled on the approach and, since "ahead" is the
    same comparison seen from either side, no two vehicles ever wait for each other."""
    best_gap, best_v = np.inf, 0.0
    for start, fid in _lanes_ahead(path, s, horizon_m):
        lane = net.lanes[fid]
        if lane.kind != "connector":
            continue
        to_merge = start + lane.length - s
        for sib in lane_drop_siblings(net, lane.fid):
            sl = net.lanes[sib].length
            pre = net.lanes[sib].predecessors[0]
            cands = [(sl - so, vo, lo, io) for so, vo, lo, io in occ.by_lane.get(sib, ())]
            cands += [(sl + net.lanes[pre].length - so, vo, lo, io) for so, vo, lo, io in occ.by_lane.get(pre, ())
                      if occ.next_fid.get(io) == sib and vo >= LANE_DROP_WAITING_MPS]
            for other_to_merge, vo, lo, io in cands:
                ahead = to_merge - other_to_merge  # how far the other is ahead, lined up at the merge
                tie = abs(ahead) < 1e-6  # (the two sides add the lengths up in different orders)
                if io != ident and (io < ident if tie else ahead > 0.0):
                    gap = ahead - 0.5 * (own_len + lo)
                    if gap < best_gap:
                        best_gap, best_v = gap, vo
        break  # the first connector ahead only
    return best_gap, best_v


#: a corner with a parallel twin (`corner_twins`) is prepared for from this far before its start (m)
CORNER_TWIN_LOOK_M = 40.0
#: a vehicle that has rounded the twin corner is out of the way once this far into its exit lane (m)
CORNER_TWIN_EXIT_M = 15.0


def corner_twins(net: RoadNetwork, connector_fid: int) -> tuple[int, ...]:
    """The turns parallel to turn connector `connector_fid`: the same turn from another lane of its road into
    another lane of the same exit road (a two-lane road rounding a corner, a double turn lane); () for a
    straight connector. Cached per network."""
    cache = net.__dict__.setdefault("_corner_twins", {})
    if connector_fid not in cache:
        ln = net.lanes[connector_fid]
        out = []
        if ln.turn in ("left", "right"):
            entry, exit_ = net.lanes[ln.predecessors[0]], net.lanes[ln.successors[0]]
            for lf in net.roadblocks[entry.group_fid].lane_fids:
                if lf == entry.fid:
                    continue
                for c in net.lanes[lf].successors:
                    other = net.lanes[c]
                    if other.turn == ln.turn and other.successors[0] != exit_.fid \
                            and net.lanes[other.successors[0]].group_fid == exit_.group_fid:
                        out.append(c)
        cache[connector_fid] = tuple(out)
    return cache[connector_fid]


def corner_twin_leader(net: RoadNetwork, path: LanePath, s: float, own_len: float, ident: int, occ: Occupancy
                       ) -> tuple[float, float]:
    """Gap (bumper to bumper m; negative while the other is alongside) and speed of the vehicle ahead in the
    next lane over through the first turn ahead on `path` that has parallel twins (`corner_twins`), once
    within CORNER_TWIN_LOOK_M of it; inf if none. The vehicles on a twin, moving on the lane before it bound
    for it (`LANE_DROP_WAITING_MPS`: cars waiting at a red light side by side pull up to their lines and settle
    the order once they move), or just out of it (CORNER_TWIN_EXIT_M) are lined up by their distance to the
    corner's end, a twin's arc length scaled to the turn's. Rounding a corner alongside another car is what
    NAVSIM's re-simulation cannot do: started from zero steering it swings out of the turn, and its TTC
    projects the box straight ahead across the next lane."""
    for start, fid in _lanes_ahead(path, s, CORNER_TWIN_LOOK_M):
        lane = net.lanes[fid]
        if lane.kind != "connector":
            continue
        twins = corner_twins(net, fid)
        if not twins:
            return np.inf, 0.0
        to_end = start + lane.length - s
        best_gap, best_v = np.inf, 0.0
        for tw in twins:
            tl = net.lanes[tw]
            scale = lane.length / tl.length
            pre, nxt = tl.predecessors[0], tl.successors[0]
            cands = [((tl.length - so) * scale, vo, lo, io) for so, vo, lo, io in occ.by_lane.get(tw, ())]
            cands += [(tl.length * scale + net.lanes[pre].length - so, vo, lo, io)
                      for so, vo, lo, io in occ.by_lane.get(pre, ())
                      if occ.next_fid.get(io) == tw and vo >= LANE_DROP_WAITING_MPS]
            cands += [(-so, vo, lo, io) for so, vo, lo, io in occ.by_lane.get(nxt, ())
                      if so - 0.5 * lo < CORNER_TWIN_EXIT_M]
            for other_to_end, vo, lo, io in cands:
                ahead = to_end - other_to_end
                if io != ident and ahead > 0.0:
                    gap = ahead - 0.5 * (own_len + lo)
                    if gap < best_gap:
                        best_gap, best_v = gap, vo
        return best_gap, best_v
    return np.inf, 0.0
