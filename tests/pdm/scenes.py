"""Small hand-built scoring contexts: a straight two-lane road along +x (tests only).

Ego lane ("lane_fwd", on route): y in [-1.75, 1.75], direction +x; oncoming lane ("lane_back", off
route): y in [1.75, 5.25]. Each lane has its own ROADBLOCK polygon. The centerline is y = 0.
The ego starts at the origin heading +x. Objects are given per track, either static (one box held at
every step) or with a box per step.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import shapely

from pipelines.pdm.context import MapLayer, SceneType, ScoringContext

X_MIN, X_MAX = -100.0, 300.0
LANE_W = 3.5


@dataclass
class Track:
    token: str
    boxes: np.ndarray  # (5,) static or (S, 5) per step (x, y, heading, length, width)
    is_agent: bool = True
    velocity: tuple[float, float] = (0.0, 0.0)
    type_name: str = "vehicle"
    steps: np.ndarray | None = None  # steps of the per-step boxes (default 0..S-1)


@dataclass
class SceneSpec:
    version: str = "v2"
    speed_mps: float = 5.0
    tracks: list[Track] = field(default_factory=list)
    intersection: tuple[float, float] | None = None  # x range of an INTERSECTION polygon over both lanes
    red_light: tuple[float, float] | None = None  # x range of a red lane connector over the ego lane
    drivable_y: tuple[float, float] = (-1.75, 5.25)
    pdm_speed_mps: float | None = None
    token: str = "0123456789abcdef"
    scene_type: SceneType = SceneType.ORIGINAL
    human_speed_mps: float | None = None


def rect(x0: float, x1: float, y0: float, y1: float) -> shapely.Polygon:
    return shapely.box(x0, y0, x1, y1)


def straight_poses(speed: float, n: int, dt: float, y: float = 0.0, x0: float = 0.0) -> np.ndarray:
    """(n, 3) poses at t = dt, 2 dt, ... (or 0.. if x0 given as the first) along +x."""
    t = np.arange(1, n + 1) * dt
    return np.stack([x0 + speed * t, np.full(n, y), np.zeros(n)], axis=-1)


def make_context(spec: SceneSpec) -> ScoringContext:
    v = spec.speed_mps
    polys, types, tokens = [], [], []
    ylo, yhi = spec.drivable_y
    polys.append(rect(X_MIN, X_MAX, ylo, 1.75)); types.append(MapLayer.ROADBLOCK); tokens.append("rb_fwd")
    polys.append(rect(X_MIN, X_MAX, 1.75, yhi)); types.append(MapLayer.ROADBLOCK); tokens.append("rb_back")
    polys.append(rect(X_MIN, X_MAX, -1.75, 1.75)); types.append(MapLayer.LANE); tokens.append("lane_fwd")
    polys.append(rect(X_MIN, X_MAX, 1.75, 5.25)); types.append(MapLayer.LANE); tokens.append("lane_back")
    if spec.intersection is not None:
        polys.append(rect(spec.intersection[0], spec.intersection[1], -1.75, 5.25))
        types.append(MapLayer.INTERSECTION); tokens.append("inter")
    n_obs = 41 if spec.version == "v2" else 51
    obj_step, obj_track, obj_box = [], [], []
    for u, tr in enumerate(spec.tracks):
        b = np.asarray(tr.boxes, dtype=np.float64)
        if b.ndim == 1:
            steps = np.arange(n_obs)
            b = np.repeat(b[None], n_obs, axis=0)
        else:
            steps = np.arange(len(b)) if tr.steps is None else np.asarray(tr.steps)
        obj_step.append(steps); obj_track.append(np.full(len(steps), u)); obj_box.append(b)
    red_step, red_ids, red_polys = [], [], []
    if spec.red_light is not None and spec.version == "v2":
        for s in range(n_obs):
            red_step.append(s); red_ids.append("lc_1")
            red_polys.append(rect(spec.red_light[0], spec.red_light[1], -1.75, 1.75))
    pdm_v = spec.speed_mps if spec.pdm_speed_mps is None else spec.pdm_speed_mps
    pdm = np.concatenate([[[0.0, 0.0, 0.0]], straight_poses(pdm_v, 50, 0.1)])
    t0 = 1_600_000_000_000_000
    past_t = t0 + np.array([-1_500_000, -1_000_000, -500_000, 0])
    past = np.zeros((4, 11))
    past[:, 0] = v * (past_t - t0) / 1e6
    past[:, 3] = v
    hv = spec.speed_mps if spec.human_speed_mps is None else spec.human_speed_mps
    init = np.zeros(11)
    init[3] = v
    cl_x = np.linspace(X_MIN, X_MAX, 401)
    return ScoringContext(
        version=spec.version,
        token=spec.token,
        log_name="test_log",
        map_location="test_map",
        scene_type=spec.scene_type,
        t0_us=t0,
        initial_state=init,
        pdm_closed_poses=pdm,
        centerline=np.stack([cl_x, np.zeros_like(cl_x), np.zeros_like(cl_x)], axis=-1),
        route_lane_ids=("lane_fwd",),
        map_polygons=np.array(polys, dtype=object),
        map_types=np.array(types, dtype=np.int64),
        map_tokens=np.array(tokens),
        num_obs_steps=n_obs,
        obj_step=np.concatenate(obj_step) if obj_step else np.zeros(0, np.int64),
        obj_track=np.concatenate(obj_track) if obj_track else np.zeros(0, np.int64),
        obj_box=np.concatenate(obj_box) if obj_box else np.zeros((0, 5)),
        track_tokens=np.array([t.token for t in spec.tracks], dtype=str),
        track_is_agent=np.array([t.is_agent for t in spec.tracks], dtype=bool),
        track_velocity=np.array([t.velocity for t in spec.tracks], dtype=np.float64).reshape(-1, 2),
        track_type=np.array([t.type_name for t in spec.tracks], dtype=str),
        red_step=np.array(red_step, dtype=np.int64),
        red_lane_connector=np.array(red_ids, dtype=str),
        red_polygons=np.array(red_polys, dtype=object),
        past_times_us=past_t,
        past_states=past,
        human_future=straight_poses(hv, 8, 0.5),
    )


def _rot(xy: np.ndarray, angle: float, t: tuple[float, float]) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y + t[0], s * x + c * y + t[1]], axis=-1)


def _wrap(a):
    return np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


def transform_context(ctx: ScoringContext, angle: float, t: tuple[float, float]) -> ScoringContext:
    """Apply one rigid motion to the whole scene (global frame)."""
    def poses(p):
        p = np.array(p, dtype=np.float64)
        p[..., :2] = _rot(p[..., :2], angle, t)
        p[..., 2] = _wrap(p[..., 2] + angle)
        return p

    def poly(g):
        coords = shapely.get_coordinates(g)
        return shapely.set_coordinates(shapely.Polygon(g), _rot(coords, angle, t))

    init = np.array(ctx.initial_state); init[:3] = poses(init[None, :3])[0]
    past = np.array(ctx.past_states); past[:, :3] = poses(past[:, :3])
    box = np.array(ctx.obj_box); box[:, :3] = poses(box[:, :3]) if len(box) else box[:, :3]
    vel = _rot(np.array(ctx.track_velocity), angle, (0.0, 0.0)) if len(ctx.track_velocity) else ctx.track_velocity
    return replace(
        ctx,
        initial_state=init,
        pdm_closed_poses=poses(ctx.pdm_closed_poses),
        centerline=poses(ctx.centerline),
        map_polygons=np.array([poly(g) for g in ctx.map_polygons], dtype=object),
        obj_box=box,
        track_velocity=vel,
        red_polygons=np.array([poly(g) for g in ctx.red_polygons], dtype=object),
        past_states=past,
    )


def with_cut_in(log, frame: int, ahead_m: float, token: str = "cutin00000000000"):
    """A copy of a scenes.model.Log with a car cutting in: at `frame` it overlaps the ego (its centre 2 m ahead of
    the rear axle, driving at 10 m/s), from `frame + 1` on it is parked `ahead_m` ahead of the ego's rear axle of
    that frame, along its heading (boxes written in each frame's ego frame, as the logs hold them)."""
    import dataclasses as _dc

    from pipelines.scenes.model import Annotations

    px, py, ph = log.frames[frame + 1].ego_pose
    park = np.array([px + ahead_m * np.cos(ph), py + ahead_m * np.sin(ph)])
    frames = list(log.frames)
    for j in range(frame, len(frames)):
        f = frames[j]
        x, y, yaw = f.ego_pose
        if j == frame:
            local, heading, speed = np.array([2.0, 0.0]), 0.0, 10.0
        else:
            c, s = np.cos(yaw), np.sin(yaw)
            d = park - [x, y]
            local, heading, speed = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]), ph - yaw, 0.0
        a = f.annotations
        frames[j] = _dc.replace(f, annotations=Annotations(
            boxes=np.vstack([a.boxes, [[local[0], local[1], 0.0, 4.8, 2.0, 1.7, heading]]]),
            names=np.append(a.names, "vehicle"), velocity_3d=np.vstack([a.velocity_3d, [[speed, 0.0, 0.0]]]),
            instance_tokens=np.append(a.instance_tokens, f"inst{j:012d}"),
            track_tokens=np.append(a.track_tokens, token)))
    return _dc.replace(log, frames=tuple(frames))
