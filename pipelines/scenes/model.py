"""Typed model of OpenScene / NAVSIM driving logs (2 Hz frame pickles).

A log file (`navsim_logs/<split>/<log_name>.pkl`) holds a list of frame dicts; `Frame` is one of them,
typed, and `Log` is the whole file with a struct-of-arrays view of the ego state for vectorised work.
`SceneWindow` is a scene as NAVSIM's SceneLoader cuts it: `num_history_frames` + `num_future_frames`
consecutive frames, keyed by the token of the current frame (index `num_history_frames - 1`).

Units: metres, seconds (timestamps in integer microseconds), radians. Global frame = the map's UTM
frame; boxes and velocities in `Annotations` are in the ego (rear-axle) frame of their own frame.
Keys and meanings follow `shared/spec/navsim-data.md` section 1.2 and `nuplan-formats.md` section 7.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.core.geometry import absolute_to_relative_se2, yaw_from_quaternion

CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
MAP_LOCATIONS = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north")
#: Box names NAVSIM maps to nuPlan agents (with velocity) and to static objects.
AGENT_NAMES = ("vehicle", "pedestrian", "bicycle", "ego")
STATIC_NAMES = ("traffic_cone", "barrier", "czone_sign", "generic_object")
KNOWN_NAMES = AGENT_NAMES + STATIC_NAMES
#: Driving command one-hot order (OpenScene): left, straight, right, unknown.
COMMANDS = ("left", "straight", "right", "unknown")
FRAME_INTERVAL_S = 0.5
FRAME_INTERVAL_US = 500_000


@dataclass(frozen=True, eq=False)
class Annotations:
    """Ground-truth boxes of one frame (OpenScene `anns`), all in that frame's ego frame.

    boxes: (N, 7) float64 [x, y, z, length, width, height, yaw].
    names: (N,) str, one of KNOWN_NAMES.
    velocity_3d: (N, 3) float64 [vx, vy, vz] m/s.
    instance_tokens: (N,) str, per-frame box tokens.
    track_tokens: (N,) str, stable across frames.
    """

    boxes: np.ndarray
    names: np.ndarray
    velocity_3d: np.ndarray
    instance_tokens: np.ndarray
    track_tokens: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @classmethod
    def empty(cls) -> "Annotations":
        return cls(np.zeros((0, 7)), np.zeros((0,), dtype="<U1"), np.zeros((0, 3)),
                   np.zeros((0,), dtype="<U1"), np.zeros((0,), dtype="<U1"))


@dataclass(frozen=True, eq=False)
class Camera:
    """One camera entry of a frame (`cams[CAM_*]`). Paths are relative to `sensor_blobs/<split>/`.

    sensor2lidar_rotation: (3, 3); sensor2lidar_translation: (3,); intrinsics: (3, 3); distortion: (5,).
    A camera without calibration (e.g. synthetic data without images) holds None arrays.
    """

    data_path: str | None
    sensor2lidar_rotation: np.ndarray | None = None
    sensor2lidar_translation: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    distortion: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Frame:
    """One 2 Hz OpenScene frame, typed. Every key of the published format has a field.

    ego_translation: (3,) global rear-axle position (m). ego_rotation: (4,) quaternion w, x, y, z.
    ego_dynamic_state: (4,) [vx, vy, ax, ay] in this frame's ego frame. driving_command: (4,) one-hot.
    traffic_lights: (lane_connector_id, is_red) pairs. roadblock_ids: route, in order.
    extra: any other keys found in the file (kept so a round trip loses nothing).
    """

    token: str
    timestamp_us: int
    log_name: str
    map_location: str
    scene_token: str
    roadblock_ids: tuple[str, ...]
    traffic_lights: tuple[tuple[int, bool], ...]
    ego_translation: np.ndarray
    ego_rotation: np.ndarray
    ego_dynamic_state: np.ndarray
    driving_command: np.ndarray
    annotations: Annotations | None
    lidar_path: str | None
    cameras: dict[str, Camera]
    log_token: str = ""
    scene_name: str = ""
    frame_idx: int = 0
    vehicle_name: str = ""
    lidar2ego_translation: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lidar2ego_rotation: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    can_bus: np.ndarray | None = None
    sample_prev: str | None = None
    sample_next: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ego_yaw(self) -> float:
        return float(yaw_from_quaternion(self.ego_rotation))

    @property
    def ego_pose(self) -> np.ndarray:
        """(3,) global rear-axle (x, y, yaw)."""
        return np.array([self.ego_translation[0], self.ego_translation[1], self.ego_yaw])


@dataclass(frozen=True, eq=False)
class Log:
    """A whole log file: its frames in time order, plus struct-of-arrays ego views.

    Properties (F = number of frames): timestamps_us (F,) int64; ego_pose (F, 3) global (x, y, yaw), the
    yaw bit for bit NAVSIM's (pyquaternion's `yaw_pitch_roll[0]`, see `yaw_from_quaternion`);
    ego_velocity (F, 2) and ego_acceleration (F, 2) in each frame's own ego frame; driving_command
    (F, 4) int64; tokens (F,) str.
    """

    name: str
    frames: tuple[Frame, ...]
    path: Path | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def map_location(self) -> str:
        return self.frames[0].map_location if self.frames else ""

    @cached_property
    def tokens(self) -> np.ndarray:
        return np.array([f.token for f in self.frames], dtype=object)

    @cached_property
    def timestamps_us(self) -> np.ndarray:
        return np.array([f.timestamp_us for f in self.frames], dtype=np.int64)

    @cached_property
    def ego_pose(self) -> np.ndarray:
        if not self.frames:
            return np.zeros((0, 3))
        trans = np.stack([f.ego_translation[:2] for f in self.frames]).astype(np.float64)
        yaw = yaw_from_quaternion(np.stack([f.ego_rotation for f in self.frames]))
        return np.concatenate([trans, yaw[:, None]], axis=1)

    @cached_property
    def ego_dynamic_state(self) -> np.ndarray:
        if not self.frames:
            return np.zeros((0, 4))
        return np.stack([np.asarray(f.ego_dynamic_state, dtype=np.float64) for f in self.frames])

    @property
    def ego_velocity(self) -> np.ndarray:
        return self.ego_dynamic_state[:, :2]

    @property
    def ego_acceleration(self) -> np.ndarray:
        return self.ego_dynamic_state[:, 2:4]

    @cached_property
    def driving_command(self) -> np.ndarray:
        if not self.frames:
            return np.zeros((0, 4), dtype=np.int64)
        return np.stack([np.asarray(f.driving_command, dtype=np.int64) for f in self.frames])


@dataclass(frozen=True, eq=False)
class SceneWindow:
    """A NAVSIM scene: frames [start, start + num_history_frames + num_future_frames) of a log.

    The scene token is the token of the current frame, index `num_history_frames - 1` of the window.
    """

    log: Log
    start: int
    num_history_frames: int = 4
    num_future_frames: int = 10

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def current_index(self) -> int:
        """Index of the current frame in the log."""
        return self.start + self.num_history_frames - 1

    @property
    def current_frame(self) -> Frame:
        return self.log.frames[self.current_index]

    @property
    def token(self) -> str:
        return self.current_frame.token

    @property
    def last_token(self) -> str:
        return self.log.frames[self.start + self.num_frames - 1].token

    @property
    def frames(self) -> tuple[Frame, ...]:
        return self.log.frames[self.start:self.start + self.num_frames]

    def future_trajectory(self, num_poses: int | None = None) -> np.ndarray:
        """NAVSIM's `Scene.get_future_trajectory`: (n, 3) future rear-axle poses in the current frame.

        Poses at t = 0.5, 1.0, ..., n * 0.5 s; the origin is not included. Bit for bit NAVSIM's: headings
        as pyquaternion gives them (`Log.ego_pose`), frames `current + 1 ... current + n` converted by
        `absolute_to_relative_se2` as one (n, 3) block, as upstream does. Ask for the n you need: BLAS may
        block a longer product differently, so the first 8 of 10 poses are not promised the bits of 8.
        """
        n = self.num_future_frames if num_poses is None else num_poses
        if n > self.num_future_frames:
            from pipelines.core.errors import ConfigError
            raise ConfigError(f"asked for {n} future poses of scene {self.token}",
                              expected=f"at most num_future_frames = {self.num_future_frames}")
        c = self.current_index
        poses = self.log.ego_pose[c:c + n + 1]
        return absolute_to_relative_se2(poses[1:], poses[0])

    def history_trajectory(self) -> np.ndarray:
        """NAVSIM's `Scene.get_history_trajectory`, bit for bit: (H, 3) history poses in the current frame
        (last = 0)."""
        c = self.current_index
        poses = self.log.ego_pose[self.start:c + 1]
        return absolute_to_relative_se2(poses, poses[-1])
