"""The scoring observation of one scene: 2 Hz annotated boxes interpolated to 10 Hz, and red lights.

Reproduces NAVSIM's metric-cache observation (shared/spec/navsim-metrics.md 2.1; upstream
`metric_cache_processor.py::_interpolate_gt_observation`, `metric_caching_utils.py::StateInterpolator`,
`_interpolate_traffic_light_status`, `pdm_observation.py::_get_traffic_light_geometries`, and
`navsim_scenario_utils.py::annotations_to_detection_tracks` for the box conversion), including its quirks:

- boxes are taken from the 2 Hz frames at t = 0, 0.5, ... T (v2 T = 4 s, v1 T = 5 s) and, per track
  token, interpolated linearly (scipy `interp1d` semantics) at t = 0, 0.1, ... T; the heading is unwrapped
  over the track's samples and re-normalised with atan2; velocity is kept only for agent types;
- a track appears at a step only when its time lies within [first seen, last seen] (float comparison of
  `k * 0.1` against `j * 0.5`, as upstream); gaps are bridged;
- a track seen in exactly one 2 Hz frame is inserted unchanged into every 10 Hz step;
- the track's type and velocity are those of its first appearance (`unique_objects`);
- red lights (v2): step k holds the 2 Hz status of frame floor(k / 5); every red lane connector whose id
  is a lane or connector of the *uncorrected* route contributes its polygon, token `red_light_<id>`.

Frames: global (map UTM), metres, radians; boxes are centred (x, y, heading, length, width).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from pipelines.core.geometry import normalize_angle
from pipelines.scenes.model import AGENT_NAMES, Frame

#: interval of the 2 Hz source frames and of the 10 Hz observation (s)
SOURCE_INTERVAL_S = 0.5
STEP_INTERVAL_S = 0.1
RED_LIGHT_PREFIX = "red_light"
#: nuPlan TrackedObjectType values: `TrackedObjects` keeps a frame's objects sorted (stably) by them
TYPE_ORDER = {"vehicle": 0, "pedestrian": 1, "bicycle": 2, "traffic_cone": 3, "barrier": 4, "czone_sign": 5,
              "generic_object": 6, "ego": 7}


@dataclass(frozen=True, eq=False)
class GlobalBoxes:
    """One frame's annotations in the global frame.

    boxes: (N, 5) (x, y, heading, length, width), centred; velocity: (N, 2) global (0 for static types);
    names: (N,) str type names; tokens: (N,) str track tokens; is_agent: (N,) bool.
    """

    boxes: np.ndarray
    velocity: np.ndarray
    names: np.ndarray
    tokens: np.ndarray
    is_agent: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def frame_boxes(frame: Frame) -> GlobalBoxes:
    """A frame's ego-frame boxes rotated by the ego yaw and shifted by the rear axle (NAVSIM's conversion),
    in nuPlan `TrackedObjects` order (stable sort by object type)."""
    ann = frame.annotations
    if ann is None or len(ann) == 0:
        z = np.zeros((0,))
        return GlobalBoxes(np.zeros((0, 5)), np.zeros((0, 2)), z.astype(str), z.astype(str), z.astype(bool))
    pose = frame.ego_pose
    yaw = pose[2]
    c, s = np.cos(yaw), np.sin(yaw)
    b = np.asarray(ann.boxes, dtype=np.float64)
    x = b[:, 0] * c - b[:, 1] * s + pose[0]
    y = b[:, 0] * s + b[:, 1] * c + pose[1]
    h = normalize_angle(normalize_angle(b[:, 6] + yaw))
    names = np.asarray(ann.names).astype(str)
    is_agent = np.isin(names, AGENT_NAMES)
    v = np.asarray(ann.velocity_3d, dtype=np.float64)[:, :2]
    vel = np.stack([v[:, 0] * c - v[:, 1] * s, v[:, 0] * s + v[:, 1] * c], axis=-1)
    vel = np.where(is_agent[:, None], vel, 0.0)
    boxes = np.stack([x, y, h, b[:, 3], b[:, 4]], axis=-1)
    order = np.argsort([TYPE_ORDER.get(n, len(TYPE_ORDER)) for n in names], kind="stable")
    tokens = np.asarray(ann.track_tokens).astype(str)
    return GlobalBoxes(boxes[order], vel[order], names[order], tokens[order], is_agent[order])


@dataclass(frozen=True, eq=False)
class Observation:
    """Per-step object instances (flattened) and per-track first-appearance attributes.

    obj_step (M,), obj_track (M,), obj_box (M, 5), obj_velocity (M, 2); track_tokens (U,),
    track_is_agent (U,), track_velocity (U, 2), track_type (U,), track_first_box (U, 5); num_steps.
    """

    num_steps: int
    obj_step: np.ndarray
    obj_track: np.ndarray
    obj_box: np.ndarray
    obj_velocity: np.ndarray
    track_tokens: np.ndarray
    track_is_agent: np.ndarray
    track_velocity: np.ndarray
    track_type: np.ndarray
    track_first_box: np.ndarray


def _interp_linear(t_knots: np.ndarray, y_knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """scipy interp1d(kind='linear') evaluation at in-range times.

    Args:
        t_knots: (n,) increasing times (n >= 2); y_knots: (n, d); t: (m,).
    Returns:
        (m, d).
    """
    idx = np.clip(np.searchsorted(t_knots, t), 1, len(t_knots) - 1)
    lo, hi = idx - 1, idx
    slope = (y_knots[hi] - y_knots[lo]) / (t_knots[hi] - t_knots[lo])[:, None]
    return slope * (t - t_knots[lo])[:, None] + y_knots[lo]


def interpolate_observation(frames: Sequence[Frame], horizon_s: float) -> Observation:
    """Interpolate 2 Hz annotations from t0 (frames[0]) to 10 Hz steps 0 .. horizon_s.

    Args:
        frames: the 2 Hz frames at t0, t0 + 0.5 s, ... (at least horizon_s / 0.5 + 1 of them).
        horizon_s: 4.0 (v2) or 5.0 (v1).
    Returns:
        Observation with num_steps = horizon_s / 0.1 + 1.
    """
    n_src = int(horizon_s / SOURCE_INTERVAL_S) + 1
    src_times = np.arange(0, horizon_s * 1 / SOURCE_INTERVAL_S + 1, 1, dtype=float) * SOURCE_INTERVAL_S
    step_times = np.arange(0, int(horizon_s / STEP_INTERVAL_S) + 1, 1, dtype=float) * STEP_INTERVAL_S
    n_steps = len(step_times)

    # knots: every (frame, object) as (time, x, y, heading, vx, vy), grouped by track in first-appearance
    # order, frame order within a track
    order: dict[str, int] = {}
    first: list[tuple[np.ndarray, np.ndarray, str, bool]] = []
    rows, track_of = [], []
    for time_s, frame in zip(src_times, frames[:n_src]):
        gb = frame_boxes(frame)
        if len(gb) == 0:
            continue
        ids = np.empty(len(gb), dtype=np.int64)
        for i, tok in enumerate(gb.tokens.tolist()):
            u = order.get(tok)
            if u is None:
                u = order[tok] = len(order)
                first.append((gb.boxes[i].copy(), gb.velocity[i].copy(), str(gb.names[i]), bool(gb.is_agent[i])))
            ids[i] = u
        r = np.empty((len(gb), 6))
        r[:, 0] = time_s
        r[:, 1:4] = gb.boxes[:, :3]
        r[:, 4:6] = gb.velocity[:, :2]
        rows.append(r)
        track_of.append(ids)
    if rows:
        track_of_all = np.concatenate(track_of)
        by_track = np.argsort(track_of_all, kind="stable")
        knot_rows = np.concatenate(rows)[by_track]
        bounds = np.searchsorted(track_of_all[by_track], np.arange(len(order) + 1))
    knots = range(len(order))

    steps, tracks, boxes, vels = [], [], [], []
    for u in knots:
        k = knot_rows[bounds[u]:bounds[u + 1]]
        box0, vel0, _name, _agent = first[u]
        if k[0, 0] == k[-1, 0]:  # seen once (start == end): the original object in every step
            steps.append(np.arange(n_steps))
            tracks.append(np.full(n_steps, u))
            boxes.append(np.repeat(box0[None], n_steps, axis=0))
            vels.append(np.repeat(vel0[None], n_steps, axis=0))
            continue
        t_k = k[:, 0]
        y_k = k[:, 1:].copy()
        y_k[:, 2] = np.unwrap(y_k[:, 2], axis=0)
        sel = np.nonzero((t_k[0] <= step_times) & (step_times <= t_k[-1]))[0]
        if len(sel) == 0:
            continue
        val = _interp_linear(t_k, y_k, step_times[sel])
        val[:, 2] = normalize_angle(val[:, 2])
        steps.append(sel)
        tracks.append(np.full(len(sel), u))
        b = np.empty((len(sel), 5))
        b[:, :3] = val[:, :3]
        b[:, 3], b[:, 4] = box0[3], box0[4]
        boxes.append(b)
        vels.append(val[:, 3:5])

    U = len(knots)
    if steps:
        obj_step = np.concatenate(steps)
        obj_track = np.concatenate(tracks)
        obj_box = np.concatenate(boxes)
        obj_vel = np.concatenate(vels)
        # order instances by step, then by type (TrackedObjects sorts each step), then first appearance
        type_code = np.array([TYPE_ORDER.get(f[2], len(TYPE_ORDER)) for f in first])
        perm = np.lexsort((obj_track, type_code[obj_track], obj_step))
        obj_step, obj_track, obj_box, obj_vel = obj_step[perm], obj_track[perm], obj_box[perm], obj_vel[perm]
    else:
        obj_step = np.zeros(0, dtype=np.int64)
        obj_track = np.zeros(0, dtype=np.int64)
        obj_box = np.zeros((0, 5))
        obj_vel = np.zeros((0, 2))

    # unique objects: the instance at the first step the token appears in
    track_velocity = np.zeros((U, 2))
    track_first_box = np.zeros((U, 5))
    if len(obj_track):
        _, first_idx = np.unique(obj_track, return_index=True)
        present = obj_track[first_idx]
        track_velocity[present] = obj_vel[first_idx]
        track_first_box[present] = obj_box[first_idx]
    track_tokens = np.array(list(order), dtype=object) if U else np.zeros(0, dtype=object)
    track_is_agent = np.array([f[3] for f in first], dtype=bool)
    track_type = np.array([f[2] for f in first], dtype=object) if U else np.zeros(0, dtype=object)
    track_velocity = np.where(track_is_agent[:, None], track_velocity, 0.0) if U else track_velocity
    return Observation(n_steps, obj_step.astype(np.int64), obj_track.astype(np.int64), obj_box, obj_vel,
                       track_tokens, track_is_agent, track_velocity, track_type, track_first_box)


def red_lights_per_step(frames: Sequence[Frame], route_lanes: dict[str, Any], num_steps: int
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Red-light polygons per 10 Hz step (sample-and-hold of the 2 Hz status, floor(k / 5)).

    Args:
        frames: 2 Hz frames from t0.
        route_lanes: id -> lane / lane-connector object of the uncorrected route.
        num_steps: number of 10 Hz steps (41 in v2).
    Returns:
        red_step (R,) int, red_lane_connector (R,) str ids, red_polygons (R,) shapely Polygons.
    """
    per_src = int(round(SOURCE_INTERVAL_S / STEP_INTERVAL_S))
    steps, ids, polys = [], [], []
    cache: dict[int, list[tuple[str, Any]]] = {}
    for k in range(num_steps):
        j = k // per_src
        if j >= len(frames):
            break
        if j not in cache:
            found = []
            for lc_id, is_red in frames[j].traffic_lights:
                sid = str(lc_id)
                if bool(is_red) and sid in route_lanes:
                    found.append((sid, route_lanes[sid].polygon))
            cache[j] = found
        for sid, poly in cache[j]:
            steps.append(k)
            ids.append(sid)
            polys.append(poly)
    return (np.array(steps, dtype=np.int64), np.array(ids, dtype=object),
            np.array(polys, dtype=object) if polys else np.zeros(0, dtype=object))
