"""cddrive's agents as a NAVSIM agent, so NAVSIM's own scripts (run_pdm_score, run_create_submission_pickle)
can run them: `agent=cddrive_agent` with the config in examples/navsim/cddrive_agent.yaml copied into
navsim/planning/script/config/common/agent/ (or given on the command line, see the README).

This module imports navsim and nuplan-devkit at import time and is imported by nothing in cddrive: only
NAVSIM's Hydra instantiation (`_target_: pipelines.evaluate.navsim_agent.CdDriveAgent`) and the `navsim`
tests load it. The agent input (navsim/agents/abstract_agent.py, navsim/common/dataclasses.py AgentInput,
main @ 0a380a9 and v1.1 alike; their AbstractAgent constructors differ and both are handled): ego statuses of
the 4 history frames (ego_velocity, ego_acceleration, driving_command in the current ego frame), the current
frame's LiDAR and (for planners with an image branch) CAM_L0 / CAM_F0 / CAM_R0, turned into PlannerInputs by
the feature store's builders (`pipelines.features.navsim_inputs`), so the planner sees the tensors
`cddrive cache-features` stores. It plans them through `PlannerAgent` as `cddrive eval` does (one scene per
forward, the diffusion noise seeded by `input_seeds` of those tensors, not by a scene token, which NAVSIM
does not hand an agent), so `requires_scene` stays False and its trajectories are `cddrive eval`'s.
"""
from __future__ import annotations

import inspect

import numpy as np
import torch
from navsim.agents.abstract_agent import AbstractAgent
from navsim.common.dataclasses import AgentInput, SensorConfig, Trajectory
from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

from pipelines.core.errors import ConfigError, ManifestMismatchError
from pipelines.core.geometry import constant_velocity_poses
from pipelines.features.navsim_inputs import planner_inputs_from_agent_input, status_from_ego_status

from .agents import PlannerAgent, SceneBatch
from .sources import load_planner, resolve_device

#: agents a NAVSIM user can run through this adapter (the privileged ones read our metric cache)
ADAPTER_AGENTS = ("cddrive", "ego-status-mlp", "constant-velocity")
#: TransFuser's (and our planner's) sensors: the current frame of the history (index 3 of 4)
CURRENT_FRAME = 3


class CdDriveAgent(AbstractAgent):
    """A NAVSIM AbstractAgent running a cddrive agent.

    Args:
        agent: cddrive | ego-status-mlp (a `cddrive train` checkpoint) | constant-velocity.
        checkpoint_path: the planner checkpoint (last.pt), loaded in `initialize` (called in every worker).
        candidate_set, num_candidates: the planner's inference-time candidate set.
        device: cpu | cuda | auto.
        trajectory_sampling: NAVSIM's output sampling (default 8 poses x 0.5 s).
    """

    requires_scene = False

    def __init__(self, agent: str = "cddrive", checkpoint_path: str | None = None, candidate_set: str = "unified",
                 num_candidates: int | None = None, device: str = "cpu",
                 trajectory_sampling: TrajectorySampling = TrajectorySampling(time_horizon=4, interval_length=0.5)):
        if "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters:  # v2
            super().__init__(trajectory_sampling, requires_scene=False)
        else:  # v1.1: AbstractAgent(requires_scene)
            super().__init__(requires_scene=False)
        self._trajectory_sampling = trajectory_sampling
        if agent not in ADAPTER_AGENTS:
            raise ConfigError(f"agent {agent!r} through NAVSIM", expected=f"one of {ADAPTER_AGENTS}",
                              fix="run human / PDM-Closed with NAVSIM's own agents, the oracle with `cddrive eval`")
        if agent != "constant-velocity" and not checkpoint_path:
            raise ConfigError(f"agent {agent} needs agent.checkpoint_path", fix="point it at a `cddrive train` last.pt")
        self._agent, self._checkpoint = agent, checkpoint_path
        self._candidate_set, self._num_candidates, self._device = candidate_set, num_candidates, device
        self._planner: PlannerAgent | None = None

    def name(self) -> str:
        return f"CdDriveAgent[{self._agent}]"

    def initialize(self) -> None:
        if self._agent != "constant-velocity":
            device = resolve_device(self._device)
            self._planner = PlannerAgent(load_planner(self._checkpoint, device), self._agent, device=device,
                                         candidate_set=self._candidate_set, num_candidates=self._num_candidates)

    def get_sensor_config(self) -> SensorConfig:
        if self._agent == "constant-velocity":
            return SensorConfig.build_no_sensors()
        if self._planner is None:
            self.initialize()
        cams = [CURRENT_FRAME] if self._planner.uses_camera else False
        return SensorConfig(cam_f0=cams, cam_l0=cams, cam_l1=False, cam_l2=False, cam_r0=cams, cam_r1=False,
                            cam_r2=False, cam_b0=False, lidar_pc=[CURRENT_FRAME])

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        sampling = self._trajectory_sampling
        if self._agent == "constant-velocity":
            velocity = status_from_ego_status(agent_input.ego_statuses[-1])[None, 4:6].astype(np.float64)
            poses = constant_velocity_poses(velocity, sampling.num_poses, sampling.interval_length)[0]
            return Trajectory(poses.astype(np.float32), sampling)
        if self._planner is None:
            self.initialize()
        inputs = planner_inputs_from_agent_input(agent_input, cameras=self._planner.uses_camera)
        out = self._planner.plan(SceneBatch(("agent-input",), None, inputs))  # the token is only a label
        if abs(out.interval_s - sampling.interval_length) > 1e-9 or out.trajectory.shape[1] != sampling.num_poses:
            raise ManifestMismatchError(f"the planner plans {out.trajectory.shape[1]} poses every {out.interval_s} s",
                                        expected=f"NAVSIM's sampling: {sampling.num_poses} every "
                                                 f"{sampling.interval_length} s",
                                        fix="set agent.trajectory_sampling to the planner's sampling")
        with torch.no_grad():
            poses = out.trajectory[0].double().numpy()
        return Trajectory(poses.astype(np.float32), sampling)
