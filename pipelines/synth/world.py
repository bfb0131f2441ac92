"""One synthetic log: set up traffic around the expert ego, simulate at 10 Hz, sample 2 Hz OpenScene frames.

What it computes: a deterministic (per seed and log index) simulation on a `RoadNetwork` and its
OpenScene frames (`pipelines.scenes.model.Frame`, every key of navsim-data.md 1.2): ego pose at the rear
axle, [vx, vy, ax, ay] in the ego frame, the driving command as OpenScene computes it (the point 20 m
further along the route centreline, lateral offset >= +2 m left, <= -2 m right; navsim-data.md 1.4), the
route `roadblock_ids` (roadblocks and roadblock connectors in driving order, the same in every frame),
`traffic_lights` (connector fid, is_red) of lit junctions near the ego, annotations in the ego frame with
stable track tokens, camera entries for all 8 cameras and the LiDAR path (and, optionally, the sweep and
the camera images: `camera_images`, rendered by camera.py).
Units: metres, seconds, radians; timestamps in integer microseconds, 500,000 apart.
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import math
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from pipelines.core.geometry import global_to_local, quaternion_from_yaw
from pipelines.scenes.model import CAMERA_NAMES, Annotations, Camera, Frame
from .camera import FRONT_CAMERAS, INTRINSICS, CameraConfig, camera_extrinsics, render_frame, scene_geometry
from .expert import Ego, ExpertConfig
from .lidar import LidarConfig, cast_sweep
from .roads import NetworkConfig, RoadNetwork
from .traffic import (EGO_FRONT_M, EGO_REAR_M, Agent, IDMParams, LanePath,
                      Occupancy, crosswalk_blocked, crosswalk_people, draw_wander, exit_blocked, idm_scalar, lane_leader,
                      left_turn_first, must_yield, place_on_walk, random_lane_walk, time_to_cover)

FRAME_DT_S = 0.5
BASE_TIME = _dt.datetime(2026, 1, 1, tzinfo=_dt.timezone.utc)


@dataclass(frozen=True)
class WorldConfig:
    """Per-log simulation parameters (units in names)."""

    frames_per_log: int = 40
    sim_dt_s: float = 0.1
    traffic_substeps: int = 2
    warmup_s: float = 3.0
    tail_s: float = 4.0
    traffic_radius_m: float = 220.0
    vehicle_spacing_min_m: float = 25.0
    vehicle_spacing_max_m: float = 80.0
    max_vehicles: int = 36
    max_parked: int = 30
    crosswalk_pedestrian_interval_s: float = 10.0
    sidewalk_pedestrians: int = 6
    roadside_static_objects: int = 4
    blocked_lane_probability: float = 0.2
    #: share of logs that start on a two-way single-lane road with a broken-down car or a work zone ahead
    #: and a gap in the oncoming traffic (the expert passes it within its lane when the car is pulled over
    #: far enough, else through the oncoming lane)
    overtake_scenario_probability: float = 0.15
    max_bicycles: int = 3
    #: other vehicles' and bicycles' lateral wander about their path (see `traffic.draw_wander`), metres
    vehicle_wander_amplitude_m: tuple[float, float] = (0.05, 0.12)
    bicycle_speed_mps: tuple[float, float] = (3.5, 6.0)
    annotation_radius_m: float = 60.0
    light_radius_m: float = 150.0
    command_lookahead_m: float = 20.0
    command_lateral_m: float = 2.0
    lidar: bool = True
    #: cameras whose images are rendered (names of camera.CAMERA_RIG; every frame lists all 8 either way)
    cameras: tuple[str, ...] = FRONT_CAMERAS
    network: NetworkConfig = field(default_factory=NetworkConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    lidar_config: LidarConfig = field(default_factory=LidarConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


def token_hex(*parts) -> str:
    """A 16-hex token, a pure function of its parts."""
    return hashlib.blake2b("/".join(map(str, parts)).encode(), digest_size=8).hexdigest()


@dataclass
class SimResult:
    """10 Hz traces of one log (T steps after warm-up) and 2 Hz object snapshots.

    ego: (T, 6) x, y, yaw, v, a, yaw_rate; ego_lane: (T,) lane fid; ref_heading: (T,); t: (T,) seconds.
    frames_objects: per frame, dict of arrays (ident, name, xy, yaw, size, vxy).
    future_path: (P, 2) the ego's driven positions followed by its planned reference (for commands).
    maneuvers, reasons: (T,) the ego's manoeuvre ("", "lane_change", "overtake", "nudge") and what limits its speed
    (`expert.Ego.step`: "free", "curve", "lead_<class>", "red", "amber", "junction_busy", "yield", ...).
    """

    ego: np.ndarray
    ego_lane: np.ndarray
    ref_heading: np.ndarray
    t: np.ndarray
    frame_steps: np.ndarray
    frames_objects: list[dict[str, np.ndarray]]
    future_path: np.ndarray
    route: list[int]
    lights: list[list[tuple[int, bool]]]
    maneuvers: list[str]
    reasons: list[str]


# --------------------------------------------------------------------------------------------- setup
#: no parked car within this distance (centre to centre, m) of the broken-down car or work zone
PARKED_CLEAR_M = 7.0
#: vehicles that start the log short of a red light start no faster than they can stop at this for it
SPAWN_STOP_DECEL_MPS2 = 2.0


def _spawn(net: RoadNetwork, cfg: WorldConfig, rng: np.random.Generator):
    lanes = [ln for ln in net.lanes.values() if ln.kind == "lane" and ln.length > 60.0]
    overtake = rng.random() < cfg.overtake_scenario_probability
    two_way_single = [ln for ln in lanes if ln.length > 105.0 and ln.oncoming_fid is not None
                      and len(net.roadblocks[ln.group_fid].lane_fids) == 1 and not ln.crosswalks]
    if overtake and two_way_single:
        start = two_way_single[int(rng.integers(len(two_way_single)))]
        s0 = float(rng.uniform(5.0, start.length - 100.0))
    else:
        overtake = False
        start = lanes[int(rng.integers(len(lanes)))]
        s0 = float(rng.uniform(5.0, start.length - 40.0))
    v0 = float(rng.uniform(0.0, 0.95) * start.speed_limit_mps)
    ego = Ego(net, start.fid, s0, v0, cfg.expert, rng)
    ex, ey = ego.x, ego.y
    agents: list[Agent] = []
    ident = 0
    blocked: set[int] = set()
    no_spawn: set[int] = set()
    # a blocked lane ahead (broken-down car or a work zone)
    if overtake or (rng.random() < cfg.blocked_lane_probability and start.length - s0 > 90.0):
        hi = start.length - s0 - (70.0 if overtake else 40.0)
        for _ in range(8):  # keep crosswalks out of the overtaking zone
            sb = s0 + float(rng.uniform(40.0, max(min(75.0, hi), 41.0)))
            if not any(c0 - 40.0 < sb < c1 + 45.0 for c0, c1, _ in start.crosswalks):
                break
        j = int(np.searchsorted(start.s, sb))
        bx, by = start.xy[j]
        bh = float(start.heading[j])
        blocked.add(start.fid)
        if overtake:  # a gap in the oncoming traffic: nobody starts on the oncoming lane
            no_spawn.add(int(start.oncoming_fid))
        if rng.random() < 0.5:  # a broken-down car, often pulled over half onto the shoulder
            # (most are pulled over by 1.3-2 m, half onto the shoulder, and are passed within the own lane)
            shift = -float(rng.uniform(1.3, 2.0)) if rng.random() < 0.6 and start.right_fid is None else 0.0
            agents.append(Agent(ident, "vehicle", np.array([4.7, 1.95, 1.6]), bx - shift * np.sin(bh),
                                by + shift * np.cos(bh), bh))
            ident += 1
        else:
            t, nrm = np.array([np.cos(bh), np.sin(bh)]), np.array([-np.sin(bh), np.cos(bh)])
            for k, (dl, dn) in enumerate(((-3.0, -0.9), (-3.0, 0.0), (-3.0, 0.9))):
                p = np.array([bx, by]) + dl * t + dn * nrm
                agents.append(Agent(ident, "traffic_cone", np.array([0.4, 0.4, 0.7]), p[0], p[1], bh))
                ident += 1
            agents.append(Agent(ident, "barrier", np.array([0.5, 2.4, 1.0]), bx, by, bh))
            ident += 1
    # bicycles at the right road edge (on the shoulder, beside the rightmost lane), slow
    edge = [ln for ln in lanes if ln.right_fid is None and ln.fid not in blocked
            and np.min(np.hypot(ln.xy[:, 0] - ex, ln.xy[:, 1] - ey)) < 90.0]
    for _ in range(int(rng.integers(0, cfg.max_bicycles + 1)) if edge else 0):
        ln = edge[int(rng.integers(len(edge)))]
        s = float(rng.uniform(2.0, ln.length - 5.0))
        walk = random_lane_walk(net, ln.fid, 300.0, rng, blocked, avoid_turns=("left",))
        v = float(rng.uniform(*cfg.bicycle_speed_mps))
        if any(net.lanes[f].turn == "left" for f in walk):
            continue  # a bicycle at the road edge would turn left across the lanes: none rides there
        path = LanePath(net, walk).arrays()
        agents.append(Agent(ident, "bicycle", np.array([1.8, 0.6, 1.7]), path=path, s=s, v=v, v0=v,
                            lateral_m=-(0.5 * ln.width_m + 0.8)))
        ident += 1
    # moving vehicles on lanes near the ego
    near = [ln for ln in net.lanes.values() if ln.kind == "lane" and ln.fid not in blocked | no_spawn
            and np.min(np.hypot(ln.xy[:, 0] - ex, ln.xy[:, 1] - ey)) < cfg.traffic_radius_m]
    cands = []
    for ln in near:
        s = float(rng.uniform(3.0, cfg.vehicle_spacing_max_m))
        while s < ln.length - 3.0:
            cands.append((ln.fid, s))
            s += float(rng.uniform(cfg.vehicle_spacing_min_m, cfg.vehicle_spacing_max_m))
    order = rng.permutation(len(cands))
    n_veh = 0
    for i in order:
        if n_veh >= cfg.max_vehicles:
            break
        fid, s = cands[i]
        ln = net.lanes[fid]
        x, y = ln.xy[min(int(np.searchsorted(ln.s, s)), len(ln.s) - 1)]
        # keep clear of the ego: 14 m all round, and on its own lane ahead the distance it covers in 2.5 s
        d_ego = float(np.hypot(x - ex, y - ey))
        if d_ego < 14.0 or (fid == start.fid and 0.0 < s - s0 < max(14.0, 2.5 * v0 + EGO_FRONT_M)):
            continue
        truck = rng.random() < 0.08
        walk = random_lane_walk(net, fid, 450.0, rng, blocked, avoid_turns=("left", "right") if truck else ())
        # a truck's box (8-11 m) would sweep the neighbouring lanes in a junction turn: trucks only go straight
        truck = truck and all(net.lanes[f].turn in ("", "straight") for f in walk)
        size = np.array([rng.uniform(8, 11), 2.5, 3.3]) if truck else \
            np.array([rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.05), rng.uniform(1.45, 1.9)])
        path = LanePath(net, walk).arrays()
        v = float(rng.uniform(0.5, 0.9) * ln.speed_limit_mps)
        if len(path.fids) > 1 and net.lanes[path.fids[1]].lit:
            # a light that is red (or about to be) when the log starts, or a permissive left turn (which
            # yields to oncoming traffic): no car starts too fast to stop for it, none starts past its line
            to_line = path.starts[1] - LIT_STOP_SETBACK_M - s - 0.5 * float(size[0])
            if net.lanes[path.fids[1]].turn == "left" \
                    or net.light_state(path.fids[1], 0.0)[1] < 2.0 + to_line / max(v, 1.0):
                if to_line < 0.5:
                    continue
                v = min(v, math.sqrt(2.0 * SPAWN_STOP_DECEL_MPS2 * (to_line - 0.5)))
        a = Agent(ident, "vehicle", size, path=path, s=s, v=v, v0=ln.speed_limit_mps * rng.uniform(0.85, 1.05))
        agents.append(a)
        ident += 1
        n_veh += 1
    # parked cars (shoulders, carparks)
    if len(net.parking_slots):
        d = np.hypot(net.parking_slots[:, 0] - ex, net.parking_slots[:, 1] - ey)
        # the broken-down car or work zone may stand on the shoulder: no parked car on top of it
        placed = np.array([[o.x, o.y] for o in agents if o.path is None and o.walk is None]).reshape(-1, 2)
        for j in np.argsort(d, kind="stable")[:cfg.max_parked]:
            if d[j] > cfg.traffic_radius_m:
                break
            px, py, ph = net.parking_slots[j]
            size = np.array([rng.uniform(4.2, 5.0), rng.uniform(1.8, 2.0), rng.uniform(1.45, 1.8)])
            if len(placed) and np.min(np.hypot(placed[:, 0] - px, placed[:, 1] - py)) < PARKED_CLEAR_M:
                continue
            agents.append(Agent(ident, "vehicle", size, float(px), float(py), float(ph)))
            ident += 1
    # pedestrians: crossing at crosswalks, walking on sidewalks
    for cw in net.crosswalks.values():
        c = 0.5 * (cw.a + cw.b)
        if np.hypot(c[0] - ex, c[1] - ey) > cfg.traffic_radius_m:
            continue
        t_s = float(rng.uniform(0.0, cfg.crosswalk_pedestrian_interval_s))
        total = cfg.warmup_s + cfg.frames_per_log * FRAME_DT_S + cfg.tail_s
        while t_s < total:
            ends = (cw.a, cw.b) if rng.random() < 0.5 else (cw.b, cw.a)
            jitter = rng.uniform(-1.2, 1.2) * (cw.b - cw.a)[::-1] / np.linalg.norm(cw.b - cw.a) * np.array([-1, 1])
            walk = np.stack([ends[0] + jitter, ends[1] + jitter])
            a = Agent(ident, "pedestrian", np.array([0.7, 0.7, rng.uniform(1.55, 1.9)]), walk=walk,
                      walk_len=float(np.linalg.norm(walk[1] - walk[0])), start_t=t_s, crosswalk=cw.fid,
                      v0=float(rng.uniform(1.1, 1.6)), active=False)
            place_on_walk(a)
            agents.append(a)
            ident += 1
            t_s += float(rng.uniform(0.6, 1.4) * cfg.crosswalk_pedestrian_interval_s)
    paths = [w for w in net.walk_paths if np.min(np.hypot(w[:, 0] - ex, w[:, 1] - ey)) < 80.0]
    for _ in range(cfg.sidewalk_pedestrians if paths else 0):
        w = paths[int(rng.integers(len(paths)))]
        if rng.random() < 0.5:
            w = w[::-1]
        seg = np.hypot(*np.diff(w, axis=0).T)
        a = Agent(ident, "pedestrian", np.array([0.7, 0.7, rng.uniform(1.55, 1.9)]), walk=w,
                  walk_len=float(seg.sum()), walk_s=float(rng.uniform(0, seg.sum())), v0=float(rng.uniform(1.0, 1.5)),
                  start_t=0.0)
        place_on_walk(a)
        agents.append(a)
        ident += 1
    for _ in range(cfg.roadside_static_objects if paths else 0):
        w = paths[int(rng.integers(len(paths)))]
        p = w[int(rng.integers(len(w)))]
        name = ("traffic_cone", "generic_object", "barrier")[int(rng.integers(3))]
        size = {"traffic_cone": [0.4, 0.4, 0.7], "generic_object": [0.8, 0.6, 1.0], "barrier": [0.5, 2.0, 1.0]}[name]
        agents.append(Agent(ident, name, np.array(size), float(p[0]), float(p[1]), float(rng.uniform(-np.pi, np.pi))))
        ident += 1
    # every path follower wanders a little about its lane centre (smooth, bounded, heading along the motion)
    wrng = np.random.default_rng(int(rng.integers(2 ** 62)))
    for a in agents:
        if a.path is not None:
            a.wander = draw_wander(wrng, cfg.vehicle_wander_amplitude_m, cfg.expert.wander_wavelength_m)
            a.x, a.y, a.yaw = a.path_pose(a.s)
    return ego, agents


def _objects(agents: list[Agent], lag_s: float = 0.0) -> dict[str, np.ndarray]:
    """Arrays over the active agents; movers are moved by `lag_s` along their motion (sub-sampled updates)."""
    act = [a for a in agents if a.active]
    poses = []
    for a in act:
        if lag_s != 0 and a.path is not None and a.v > 0:
            poses.append(a.path_pose(a.s + a.v * lag_s))
        elif lag_s != 0 and a.walk is not None and (a.vx or a.vy):
            poses.append((a.x + a.vx * lag_s, a.y + a.vy * lag_s, a.yaw))
        else:
            poses.append((a.x, a.y, a.yaw))
    return {"xy": np.array([[p[0], p[1]] for p in poses]).reshape(-1, 2),
            "yaw": np.array([p[2] for p in poses]), "size": np.array([a.size for a in act]).reshape(-1, 3),
            "vxy": np.array([[a.vx, a.vy] for a in act]).reshape(-1, 2),
            "static": np.array([a.path is None and a.walk is None for a in act], dtype=bool),
            "is_vru": np.array([a.name in ("pedestrian", "bicycle") for a in act], dtype=bool),
            "ident": np.array([a.ident for a in act], dtype=np.int64),
            "name": np.array([a.name for a in act], dtype=object)}


def _lagged(objs: dict[str, np.ndarray], lag_s: float) -> dict[str, np.ndarray]:
    """`objs` with every object moved forward by `lag_s` along its velocity (linear; at most one sub-step)."""
    if lag_s == 0 or len(objs["yaw"]) == 0:
        return objs
    out = dict(objs)
    out["xy"] = objs["xy"] + lag_s * objs["vxy"]
    return out


# --------------------------------------------------------------------------------------------- simulation
def simulate_log(net: RoadNetwork, cfg: WorldConfig, rng: np.random.Generator) -> SimResult:
    """Simulate one log at `cfg.sim_dt_s` and keep the traces the frames need."""
    ego, agents = _spawn(net, cfg, rng)
    dt = cfg.sim_dt_s
    n_warm = int(round(cfg.warmup_s / dt))
    per_frame = int(round(FRAME_DT_S / dt))
    n_log = cfg.frames_per_log * per_frame
    n_tail = int(round(cfg.tail_s / dt))
    n_total = n_warm + n_log + n_tail
    idm = IDMParams()
    stop_idm = IDMParams(time_gap_s=0.8, min_gap_m=0.5)
    ego_tr, lane_tr, head_tr, man_tr, why_tr = [], [], [], [], []
    frames_objects, lights = [], []
    frame_steps = []
    lit = [i for i in net.intersections.values() if i.lit]
    for step in range(n_total):
        t = step * dt
        occ, junction_busy = traffic_state(net, agents, ego)
        crosswalk_busy = crosswalk_people(net, agents)
        # traffic is advanced every `traffic_substeps` steps and its objects are captured at those steps
        # (before advancing): on the steps in between the captured objects are this much behind time t
        lag = (step % cfg.traffic_substeps) * dt
        if step % cfg.traffic_substeps == 0:  # traffic state changes only on its own steps
            objs_now = _objects(agents)
        # record frames (after warm-up, every 0.5 s)
        if step >= n_warm:
            ego_tr.append([ego.x, ego.y, ego.yaw, ego.v, ego.a, ego.yaw_rate])
            lane_tr.append(ego.lane_fid)
            head_tr.append(ego.ref_heading)
            man_tr.append(ego.maneuver)
            why_tr.append(ego.why)
            if (step - n_warm) % per_frame == 0 and (step - n_warm) // per_frame < cfg.frames_per_log:
                frame_steps.append(step - n_warm)
                frames_objects.append(_lagged(objs_now, lag))
                near = [i for i in lit if np.hypot(i.center[0] - ego.x, i.center[1] - ego.y) < cfg.light_radius_m]
                lights.append([(c, bool(net.light_state(c, t)[0])) for i in near for c in i.connector_fids])
        # ego
        objs = _lagged(objs_now, lag)
        ego.step(t, dt, objs, occ, junction_busy, crosswalk_busy, decide=(step % 5 == 0))
        # vehicles
        if step % cfg.traffic_substeps == 0:
            tdt = dt * cfg.traffic_substeps
            for a in agents:
                if a.path is not None and a.active:
                    _step_vehicle(net, a, t, tdt, occ, junction_busy, crosswalk_busy, idm, stop_idm)
                elif a.walk is not None:
                    _step_pedestrian(net, a, t, tdt, occ)
    future = np.array([[e[0], e[1]] for e in ego_tr])
    s_end = ego.s
    ext = np.array([ego.path.pose_at(s_end + d)[:2] for d in np.arange(1.0, 120.0, 1.0)])
    future_path = np.concatenate([future, ext])
    route = _route_roadblocks(net, lane_tr, ego)
    return SimResult(ego=np.array(ego_tr), ego_lane=np.array(lane_tr), ref_heading=np.array(head_tr),
                     t=np.arange(len(ego_tr)) * dt, frame_steps=np.array(frame_steps),
                     frames_objects=frames_objects, future_path=future_path, route=route, lights=lights,
                     maneuvers=man_tr, reasons=why_tr)


def traffic_state(net: RoadNetwork, agents: list[Agent], ego: Ego) -> tuple[Occupancy, dict[int, set[int]]]:
    """Who is where at this step: the lane occupancy of the vehicles and the ego (bicycles ride on the
    shoulder and are not in it) and, per lit intersection, the phase groups with a vehicle inside (on one of
    its connectors, or committed to one: too close to its line to stop)."""
    occ = Occupancy()
    junction_busy: dict[int, set[int]] = {}

    def inside(conn) -> None:  # a vehicle inside lit connector `conn`'s junction, in its phase group
        junction_busy.setdefault(conn.intersection_fid, set()).add(conn.phase)

    for a in agents:
        if a.path is not None and a.active and a.name != "bicycle":
            k, fid, s_in = a.path.lane_at(a.s)
            occ.add(fid, s_in, a.v, float(a.size[0]), a.ident)
            ln = net.lanes[fid]
            if ln.kind == "lane" and k + 1 < len(a.path.fids):
                nxt = net.lanes[a.path.fids[k + 1]]
                _note_next_turn(occ, a.ident, nxt, a.committed)
                if nxt.lit and nxt.fid in a.committed:
                    inside(nxt)
            if ln.kind == "connector" and ln.lit:
                inside(ln)
    ek, efid, es_in = ego.path.lane_at(ego.s)
    occ.add(efid, es_in + 0.5 * (EGO_FRONT_M - EGO_REAR_M), ego.v, EGO_FRONT_M + EGO_REAR_M, -1)
    eln = net.lanes[efid]
    if ego.maneuver == "overtake" and eln.oncoming_fid is not None and float(ego.offset(np.array(ego.s))) > 0.8:
        onc = net.lanes[eln.oncoming_fid]  # oncoming traffic sees the ego in its lane
        occ.add(onc.fid, onc.length - es_in - 0.5 * (EGO_FRONT_M - EGO_REAR_M), ego.v, EGO_FRONT_M + EGO_REAR_M, -1)
    if eln.kind == "lane" and ek + 1 < len(ego.path.fids):
        _note_next_turn(occ, -1, net.lanes[ego.path.fids[ek + 1]], ego.committed)
    if eln.kind == "connector" and eln.lit:
        inside(eln)
    return occ, junction_busy


def _note_next_turn(occ: Occupancy, ident: int, nxt, committed: set[int]) -> None:
    """Record in `occ` the connector `nxt`, next after the lane vehicle `ident` is on, and whether it has
    committed to it as a permissive left turn (`committed`: the connectors it has committed to)."""
    occ.next_fid[ident] = nxt.fid
    if nxt.turn == "left" and nxt.fid in committed:
        occ.left_committed.add(ident)


def _route_roadblocks(net: RoadNetwork, lane_trace: list[int], ego: Ego) -> list[int]:
    route: list[int] = []
    fids = list(lane_trace)
    k, _, _ = ego.path.lane_at(ego.s)
    fids += ego.path.fids[k:k + 4]
    for f in fids:
        g = net.lanes[f].group_fid
        if not route or route[-1] != g:
            if g in route:  # a loop: keep the first visit order, do not repeat
                continue
            route.append(g)
    return route


#: pedestrians at a mid-block crosswalk step out only if every approaching vehicle is at least this many
#: seconds (at its speed) and PEDESTRIAN_GAP_MIN_M short of it: the accepted gap of crossing studies
#: (4-5 s); a shorter one has people step out in front of a car too fast to stop comfortably
PEDESTRIAN_GAP_S = 4.0
PEDESTRIAN_GAP_MIN_M = 25.0
CROSSWALK_LOOKBACK_M = 70.0

#: other vehicles wait this far short of a lit junction's connectors (a stop line set back from the
#: corner): a car turning right out of the crossing road passes just in front of the waiting queue, and
#: NAVSIM's TTC projects it 0.9 s ahead along its heading, which points at the queue mid-turn
LIT_STOP_SETBACK_M = 4.0


#: other vehicles take curves at up to this lateral acceleration (m/s^2), and none slower than
#: AGENT_MIN_CURVE_MPS
AGENT_LAT_ACCEL_MPS2 = 2.0
AGENT_MIN_CURVE_MPS = 3.0


def _curve_speed(curvature: float) -> float:
    """The speed (m/s) at which other vehicles take a curve of |curvature| (1/m)."""
    return max(math.sqrt(AGENT_LAT_ACCEL_MPS2 / max(curvature, 1e-4)), AGENT_MIN_CURVE_MPS)


def _connector_speed(net: RoadNetwork, ln) -> float:
    """Other vehicles' curve speed through connector `ln` (its tightest point; cached per network)."""
    cache = net.__dict__.setdefault("_agent_connector_speed", {})
    if ln.fid not in cache:
        cache[ln.fid] = _curve_speed(float(np.max(np.abs(ln.curvature))))
    return cache[ln.fid]


def _step_vehicle(net, a: Agent, t, dt, occ, junction_busy, crosswalk_busy, idm, stop_idm) -> None:
    gap, v_lead = lane_leader(net, a.path, a.s, float(a.size[0]), a.ident, occ)
    i = a.path.index_at(a.s)
    if a.v0_cache is None or i >= a.v0_cache[0]:  # desired speed (limit, curves), refreshed every ~10 m
        j = a.path.index_at(a.s + 30.0)
        kmax = float(np.max(np.abs(a.path.curvature[i:j + 1])))
        a.v0_cache = (a.path.index_at(a.s + 10.0), min(a.v0, float(a.path.speed[i]), _curve_speed(kmax)))
    v0 = a.v0_cache[1]
    acc = idm_scalar(a.v, v0, gap, v_lead, idm)
    # stop lines: red lights, busy junctions, busy crosswalks
    k0, _, _ = a.path.lane_at(a.s)
    front = a.s + 0.5 * float(a.size[0])
    for k in range(k0, len(a.path.fids)):
        start = a.path.starts[k]
        if start - a.s > 70.0:
            break
        ln = net.lanes[a.path.fids[k]]
        stop = None
        for c0, c1, cw in ln.crosswalks:
            if start + c0 - 1.0 > front - 0.3 and crosswalk_blocked(net, ln.fid, cw, crosswalk_busy):
                stop = start + c0 - 1.0
                break
        if stop is None and ln.kind == "connector" and not ln.lit and ln.fid not in a.committed:
            line = start - 1.0
            if line < front - 0.3:
                a.committed.add(ln.fid)
            elif exit_blocked(net, ln.fid, float(a.size[0]), occ, a.ident):
                stop = line
        if stop is None and ln.kind == "connector" and ln.lit and ln.fid not in a.committed:
            line = start - LIT_STOP_SETBACK_M
            if line < front - 0.3:
                a.committed.add(ln.fid)
            else:
                red, t_red = net.light_state(ln.fid, t)
                busy = junction_busy.get(ln.intersection_fid, set()) - {ln.phase}
                busy = busy or exit_blocked(net, ln.fid, float(a.size[0]), occ, a.ident) \
                    or (ln.turn == "left" and must_yield(net, ln.fid, occ, a.ident)) \
                    or (ln.turn != "left" and left_turn_first(net, ln.fid, occ, a.ident, a.v, line - front))
                # to the connector at the desired speed, through it no faster than its curve speed
                through = ln.length + 0.5 * a.size[0] + 1.0
                v_turn = min(v0, _connector_speed(net, ln))
                t_clear = max(time_to_cover(start - a.s + through, a.v, 1.4, v0),
                              time_to_cover(start - a.s, a.v, 1.4, v0) + through / v_turn)
                if not red and not busy and t_red > t_clear + 0.5:
                    # a junction is committed to only once the vehicle can no longer stop comfortably short of
                    # the line: until then the light, cross traffic inside the junction, a left turner from the
                    # other side that has started and (for a left turn) oncoming traffic are checked every step
                    if line - front < 2.0 + a.v ** 2 / 6.0:
                        a.committed.add(ln.fid)
                elif not red and not busy and a.v ** 2 / (2 * max(line - front, 0.1)) > 3.0:
                    a.committed.add(ln.fid)
                else:
                    stop = line
        if stop is not None:
            acc = min(acc, idm_scalar(a.v, v0, stop - front, 0.0, stop_idm))
            break
    acc = min(max(acc, -6.0), 2.0)
    v_new = max(0.0, a.v + acc * dt)
    a.s += 0.5 * (a.v + v_new) * dt
    a.v, a.a = v_new, acc
    if a.s >= a.path.length - 1.0:
        a.active = False
        return
    a.x, a.y, a.yaw = a.path_pose(a.s)
    a.vx, a.vy = a.v * math.cos(a.yaw), a.v * math.sin(a.yaw)


def crosswalk_approaches(net: RoadNetwork, cw_fid: int) -> list[tuple[int, float]]:
    """The lanes from which vehicles approach crosswalk `cw_fid`: [(lane fid, base m)], a vehicle at s on
    that lane being base - s short of the crosswalk's near edge. The crossed lanes themselves and, back along
    their predecessors, every lane that starts less than CROSSWALK_LOOKBACK_M short of the crosswalk (a
    crosswalk sits 20-40 m into its road, so a car coming at speed is still on the lane before it)."""
    cache = net.__dict__.setdefault("_crosswalk_approaches", {})
    if cw_fid not in cache:
        out: list[tuple[int, float]] = []
        for f in net.crosswalks[cw_fid].lane_fids:
            c0 = next(c[0] for c in net.lanes[f].crosswalks if c[2] == cw_fid)
            todo, seen = [(f, c0)], {f}
            while todo:
                fid, base = todo.pop()
                out.append((fid, base))
                if base < CROSSWALK_LOOKBACK_M:
                    for p in net.lanes[fid].predecessors:
                        if p not in seen:
                            seen.add(p)
                            todo.append((p, base + net.lanes[p].length))
        cache[cw_fid] = out
    return cache[cw_fid]


def _step_pedestrian(net, a: Agent, t, dt, occ) -> None:
    if a.crosswalk is not None:
        if not a.active:
            if t < a.start_t:
                return
            # wait at the kerb while a vehicle would reach the crosswalk within the accepted gap
            for fid, base in crosswalk_approaches(net, a.crosswalk):
                for so, vo, lo, io in occ.by_lane.get(fid, ()):
                    if -2.0 < base - so < max(PEDESTRIAN_GAP_MIN_M, PEDESTRIAN_GAP_S * vo):
                        return
            a.active = True
        a.walk_s += a.v0 * dt
        if a.walk_s >= a.walk_len:
            a.active = False
            a.walk = None
            a.vx = a.vy = 0.0
            return
    else:
        a.walk_s += a.v0 * dt
        if a.walk_s >= a.walk_len:
            a.walk_s = a.walk_len
            a.vx = a.vy = 0.0
            place_on_walk(a)
            return
    place_on_walk(a)
    a.vx, a.vy = a.v0 * np.cos(a.yaw), a.v0 * np.sin(a.yaw)


# --------------------------------------------------------------------------------------------- frames
def driving_commands(sim: SimResult, cfg: WorldConfig) -> np.ndarray:
    """(F, 4) one-hot commands (left, straight, right, unknown) from the route 20 m ahead (OpenScene rule)."""
    path = sim.future_path
    seg = np.hypot(*np.diff(path, axis=0).T)
    cs = np.concatenate([[0.0], np.cumsum(seg)])
    out = np.zeros((len(sim.frame_steps), 4), dtype=np.int64)
    for f, st in enumerate(sim.frame_steps):
        target = cs[st] + cfg.command_lookahead_m
        if target > cs[-1]:
            out[f, 3] = 1
            continue
        p = np.array([np.interp(target, cs, path[:, 0]), np.interp(target, cs, path[:, 1])])
        origin = np.array([path[st, 0], path[st, 1], sim.ref_heading[st]])
        lat = global_to_local(np.array([[p[0], p[1], 0.0]]), origin)[0, 1]
        out[f, 0 if lat >= cfg.command_lateral_m else (2 if lat <= -cfg.command_lateral_m else 1)] = 1
    return out


def _camera(log_name: str, name: str, token: str) -> Camera:
    """The `cams[name]` entry of a frame: the image path (relative to sensor_blobs/<split>/) and the rig's
    calibration; the images are rendered with the pinhole model, so the distortion is zero."""
    rot, trans = camera_extrinsics(name)
    return Camera(data_path=f"{log_name}/{name}/{token}.jpg", sensor2lidar_rotation=rot,
                  sensor2lidar_translation=trans, intrinsics=INTRINSICS.copy(), distortion=np.zeros(5))


def frame_time_s(sim: SimResult, cfg: WorldConfig, f: int) -> float:
    """Simulation time (s) of frame f: the time its lights, objects and ego state were recorded at."""
    return (round(cfg.warmup_s / cfg.sim_dt_s) + int(sim.frame_steps[f])) * cfg.sim_dt_s


def camera_images(net: RoadNetwork, sim: SimResult, frames: list[Frame], cfg: WorldConfig
                  ) -> Iterator[tuple[str, object]]:
    """(data_path, PIL image) of every camera in `cfg.cameras` of every frame, one at a time (see
    `camera.render_frame`); data_path is the frame's `cams[...]` path, relative to sensor_blobs/<split>/."""
    if not cfg.cameras:
        return
    scene = scene_geometry(net, cfg.camera)
    for f, fr in enumerate(frames):
        st = int(sim.frame_steps[f])
        images = render_frame(scene, sim.ego[st, :3], sim.frames_objects[f], frame_time_s(sim, cfg, f),
                              cfg.cameras, cfg.camera)
        for name, image in images.items():
            yield fr.cameras[name].data_path, image


def build_frames(net: RoadNetwork, sim: SimResult, cfg: WorldConfig, *, log_name: str, log_index: int,
                 seed: int, vehicle_name: str) -> tuple[list[Frame], list[np.ndarray | None]]:
    """The OpenScene frames of a simulated log and (when cfg.lidar) their (6, N) float32 sweeps."""
    commands = driving_commands(sim, cfg)
    t0_us = int((BASE_TIME + _dt.timedelta(hours=log_index)).timestamp() * 1_000_000)
    tokens = [token_hex(seed, log_index, "frame", f) for f in range(len(sim.frame_steps))]
    scene_token = token_hex(seed, log_index, "scene")
    log_token = token_hex(seed, log_index, "log")
    route = tuple(str(r) for r in sim.route)
    kerbs = net.kerbs
    frames, sweeps = [], []
    for f, st in enumerate(sim.frame_steps):
        x, y, yaw, v, a, yr = sim.ego[st]
        objs = sim.frames_objects[f]
        d = np.hypot(objs["xy"][:, 0] - x, objs["xy"][:, 1] - y) if len(objs["yaw"]) else np.zeros(0)
        keep = d < cfg.annotation_radius_m
        origin = np.array([x, y, yaw])
        if np.any(keep):
            loc = global_to_local(np.concatenate([objs["xy"][keep], objs["yaw"][keep, None]], axis=1), origin)
            size = objs["size"][keep]
            boxes = np.concatenate([loc[:, :2], 0.5 * size[:, 2:3], size, loc[:, 2:3]], axis=1)
            c, s = np.cos(yaw), np.sin(yaw)
            vxy = objs["vxy"][keep]
            vel = np.stack([c * vxy[:, 0] + s * vxy[:, 1], -s * vxy[:, 0] + c * vxy[:, 1], np.zeros(len(vxy))], 1)
            ids = objs["ident"][keep]
            anns = Annotations(boxes=boxes, names=np.asarray(objs["name"][keep], dtype=str), velocity_3d=vel,
                               instance_tokens=np.array([token_hex(seed, log_index, "inst", i, f) for i in ids],
                                                        dtype=object),
                               track_tokens=np.array([token_hex(seed, log_index, "track", i) for i in ids],
                                                     dtype=object))
        else:
            anns = Annotations.empty()
        lidar_path = f"{log_name}/MergedPointCloud/{tokens[f]}.pcd"
        if cfg.lidar:
            kd = np.minimum(np.hypot(kerbs[:, 0, 0] - x, kerbs[:, 0, 1] - y), np.hypot(kerbs[:, 1, 0] - x, kerbs[:, 1, 1] - y))
            kl = kerbs[kd < cfg.lidar_config.max_range_m + 5.0]
            kl_local = global_to_local(np.concatenate([kl.reshape(-1, 2), np.zeros((len(kl) * 2, 1))], 1),
                                       origin)[:, :2].reshape(-1, 2, 2)
            lidar_boxes = anns.boxes if len(anns) else np.zeros((0, 7))
            noise_rng = np.random.default_rng([seed, log_index, f, 7])
            sweeps.append(cast_sweep(lidar_boxes, np.asarray(anns.names), kl_local, cfg.lidar_config, noise_rng))
        else:
            sweeps.append(None)
        can_bus = np.zeros(18)
        can_bus[:3] = (x, y, 0.0)
        can_bus[3:7] = quaternion_from_yaw(yaw)
        can_bus[7:9] = (a, v * yr)
        can_bus[10] = v
        can_bus[15] = yr
        frames.append(Frame(
            token=tokens[f], timestamp_us=t0_us + f * 500_000, log_name=log_name, map_location=net.location,
            scene_token=scene_token, roadblock_ids=route, traffic_lights=tuple(sim.lights[f]),
            ego_translation=np.array([x, y, 0.0]), ego_rotation=quaternion_from_yaw(yaw),
            ego_dynamic_state=np.array([v, 0.0, a, v * yr]), driving_command=commands[f], annotations=anns,
            lidar_path=lidar_path, cameras={c: _camera(log_name, c, tokens[f]) for c in CAMERA_NAMES},
            log_token=log_token, scene_name=f"log-{log_index:04d}-{scene_token}", frame_idx=f,
            vehicle_name=vehicle_name, lidar2ego_translation=np.zeros(3),
            lidar2ego_rotation=np.array([1.0, 0.0, 0.0, 0.0]), can_bus=can_bus,
            sample_prev=tokens[f - 1] if f > 0 else None,
            sample_next=tokens[f + 1] if f + 1 < len(sim.frame_steps) else None))
    return frames, sweeps
