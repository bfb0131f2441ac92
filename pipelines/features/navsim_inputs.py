"""The planner's inputs from a NAVSIM `AgentInput`, through the feature store's own builders.

NAVSIM's agents receive an `AgentInput` (navsim/common/dataclasses.py, main @ 0a380a9 and v1.1): per history
frame an `EgoStatus` (ego_velocity, ego_acceleration, driving_command in the current ego frame), `Cameras`
(cam_l0 / cam_f0 / cam_r0 ... with an `image` (1080, 1920, 3) uint8 RGB) and a `Lidar` (`lidar_pc` (6, N)
float32 rows x, y, z, intensity, ring, lidar id). TransFuser (and our planner) reads the current frame, the
last of each list. The tensors are made exactly as `cddrive cache-features` makes them (`builders`
lidar_histogram / stitch_cameras, `dataset.planner_inputs`), so a planner sees the same values inside
NAVSIM as in `cddrive eval`. Duck-typed: nothing of navsim is imported here.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from pipelines.core.errors import MissingDataError

from .batch import PlannerInputs
from .builders import lidar_histogram, stitch_cameras
from .config import FeatureConfig
from .dataset import planner_inputs


def status_from_ego_status(ego_status: Any) -> np.ndarray:
    """(8,) float32: driving command one-hot (4), velocity (2), acceleration (2) of a NAVSIM EgoStatus."""
    return np.concatenate([np.asarray(ego_status.driving_command, dtype=np.float32).reshape(4),
                           np.asarray(ego_status.ego_velocity, dtype=np.float32).reshape(2),
                           np.asarray(ego_status.ego_acceleration, dtype=np.float32).reshape(2)])


def planner_inputs_from_agent_input(agent_input: Any, *, cameras: bool = True,
                                    config: FeatureConfig = FeatureConfig()) -> PlannerInputs:
    """PlannerInputs (batch of one) of a NAVSIM AgentInput's current frame.

    Args:
        agent_input: navsim.common.dataclasses.AgentInput with the current frame's LiDAR (and CAM_L0, CAM_F0,
            CAM_R0 when `cameras`) loaded (the agent's SensorConfig asks for them).
        cameras: build the camera input (False for LiDAR-only planners: camera None).
    Returns:
        PlannerInputs: camera (1, 3, 256, 1024) or None, lidar (1, 1, 256, 256), status (1, 8).
    Raises:
        MissingDataError: the sensor data the planner needs is not in the AgentInput.
    """
    lidar_pc = agent_input.lidars[-1].lidar_pc
    if lidar_pc is None:
        raise MissingDataError("the AgentInput has no LiDAR point cloud for the current frame",
                               fix="the agent's get_sensor_config must include lidar_pc of the current frame")
    lidar = torch.from_numpy(lidar_histogram(np.asarray(lidar_pc), config))[None, None]       # (1, 1, 256, 256)
    camera = None
    if cameras:
        cams = agent_input.cameras[-1]
        images = [getattr(cams, name).image for name in ("cam_l0", "cam_f0", "cam_r0")]
        if any(img is None for img in images):
            raise MissingDataError("the AgentInput lacks CAM_L0 / CAM_F0 / CAM_R0 images of the current frame",
                                   fix="the agent's get_sensor_config must include those cameras")
        camera = torch.from_numpy(stitch_cameras(*[np.asarray(i) for i in images]))[None]    # (1, 256, 1024, 3)
    status = torch.from_numpy(status_from_ego_status(agent_input.ego_statuses[-1]))[None]      # (1, 8)
    return planner_inputs(lidar, camera, status, config.hist_max_per_pixel)
