"""Upstream NAVSIM as a reference to compare against, when it happens to be importable.

NAVSIM is not a dependency of cddrive: this module imports it lazily, only when a parity test or a
benchmark asks for it, and builds NAVSIM's own evaluation objects the way its scripts do (metric caching
with `MetricCacheProcessor`, one processor reused for every scene of a log in window order as a caching
worker does (`navsim/planning/metric_caching/caching.py`); scoring with one `pdm_score` call per trajectory,
PDM-Closed as proposal 0; v2 = main with log-replay traffic and the scorer's default human filter, v1 = tag
v1.1; the TransFuser feature and target builders for the feature-store parity tests). The installed NAVSIM
decides the version. Nothing here is used by cddrive's own stages.
"""
from __future__ import annotations

import dataclasses
import importlib.util
import lzma
import os
import pickle
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

MAP_VERSION = "nuplan-maps-v1.0"


def navsim_version() -> str | None:
    """"v2" (NAVSIM main), "v1" (tag v1.1) or None when navsim is not importable."""
    if importlib.util.find_spec("navsim") is None:
        return None
    return "v2" if importlib.util.find_spec("navsim.traffic_agents_policies") else "v1"


def writable_maps_root(maps_root: str | Path) -> Path:
    """nuPlan's map DB creates `.maplocks` in the maps root: use a temporary copy of a read-only root."""
    maps_root = Path(maps_root)
    if os.stat(maps_root).st_mode & stat.S_IWUSR:
        return maps_root
    copy = Path(tempfile.mkdtemp(prefix="cddrive-maps-")) / "maps"
    shutil.copytree(maps_root, copy)
    return copy


class NavsimReference:
    """NAVSIM's metric cache and scorer for scenes given as OpenScene frame dicts.

    Args:
        maps_root: the nuPlan maps root of the scenes (set as NUPLAN_MAPS_ROOT before navsim is imported).
    Raises:
        ImportError: navsim (or nuplan-devkit, hydra) is not importable.
    """

    def __init__(self, maps_root: str | Path) -> None:
        self.maps_root = writable_maps_root(maps_root)
        os.environ["NUPLAN_MAPS_ROOT"] = str(self.maps_root)  # navsim reads it at import time
        version = navsim_version()
        if version is None:
            raise ImportError("navsim is not importable")
        import navsim
        from hydra.utils import instantiate
        from navsim.planning.metric_caching.metric_cache_processor import MetricCacheProcessor
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
        from omegaconf import OmegaConf

        self.version = version
        cfg_dir = Path(navsim.__file__).parent / "planning" / "script" / "config"
        if version == "v2":
            cfg = OmegaConf.create({
                "proposal_sampling": OmegaConf.load(cfg_dir / "common" / "default_common.yaml").proposal_sampling,
                "simulator": OmegaConf.load(cfg_dir / "pdm_scoring" / "default_run_pdm_score.yaml").simulator,
                "scorer": OmegaConf.load(cfg_dir / "pdm_scoring" / "scorer" / "pdm_scorer.yaml"),
                "policy": OmegaConf.load(cfg_dir / "common" / "traffic_agents_policy" /
                                         "log_replay_traffic_agents.yaml").non_reactive})
            self.simulator, self.scorer = instantiate(cfg.simulator), instantiate(cfg.scorer)
            self.policy = instantiate(cfg.policy, self.simulator.proposal_sampling)
            self._new_processor = lambda: MetricCacheProcessor(  # noqa: E731
                None, True, TrajectorySampling(num_poses=40, interval_length=0.1))
        else:
            params = OmegaConf.load(cfg_dir / "pdm_scoring" / "default_scoring_parameters.yaml")
            self.simulator, self.scorer, self.policy = instantiate(params.simulator), instantiate(params.scorer), None
            self._new_processor = lambda: MetricCacheProcessor(  # noqa: E731
                Path(tempfile.mkdtemp(prefix="cddrive-navsim-cache-")), True)
        self.processor = self._new_processor()

    def metric_cache(self, frame_dicts: list[dict[str, Any]], num_history_frames: int = 4,
                     num_future_frames: int = 10, processor: Any = None) -> Any:
        """NAVSIM's MetricCache of one scene (its window of frame dicts, history first), computed by `processor`
        (default: this reference's own, reused across calls as a caching worker reuses it)."""
        from navsim.common.dataclasses import Scene, SensorConfig
        from navsim.planning.scenario_builder.navsim_scenario import NavSimScenario

        scene = Scene.from_scene_dict_list(frame_dicts, None, num_history_frames=num_history_frames,
                                           num_future_frames=num_future_frames,
                                           sensor_config=SensorConfig.build_no_sensors())
        cache = (processor or self.processor).compute_metric_cache(
            NavSimScenario(scene, map_root=str(self.maps_root), map_version=MAP_VERSION))
        if self.version == "v1":  # v1.1 writes the lzma pickle and returns its index entry
            with lzma.open(cache.file_name, "rb") as fh:
                cache = pickle.load(fh)
        return cache

    def log_metric_caches(self, scenes: list[list[dict[str, Any]]], num_history_frames: int = 4,
                          num_future_frames: int = 10, fresh_per_scene: bool = False
                          ) -> list[tuple[Any, list[str]]]:
        """NAVSIM's metric caches of one log's scenes (windows of frame dicts, in the split's order) as one caching
        worker builds them: one new MetricCacheProcessor visiting them in order, so PDM-Closed keeps its collided
        set from scene to scene. `fresh_per_scene`: a new processor per scene instead.

        Returns:
            Per scene, (MetricCache, PDM-Closed's `collided_track_ids` after it).
        """
        out = []
        processor = self._new_processor()
        for frames in scenes:
            if fresh_per_scene:
                processor = self._new_processor()
            cache = self.metric_cache(frames, num_history_frames, num_future_frames, processor)
            out.append((cache, list(processor._pdm_closed._observation.collided_track_ids)))
        return out

    def score(self, metric_cache: Any, poses: np.ndarray, interval_s: float = 0.5) -> dict[str, float]:
        """Sub-scores of one trajectory (n, 3) as NAVSIM evaluates it; v2 `score` = the one-stage final score
        with EC left out (multiplicative product x weighted mean of EP, TTC, LK, HC); `progress_m` = the raw
        progress of the trajectory (the scorer's `_progress_raw` of the [PDM-Closed, agent] batch)."""
        from navsim.common.dataclasses import Trajectory
        from navsim.evaluate import pdm_score as nps
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

        traj = Trajectory(np.asarray(poses), TrajectorySampling(num_poses=len(poses), interval_length=interval_s))
        kwargs = dict(metric_cache=metric_cache, model_trajectory=traj, simulator=self.simulator,
                      future_sampling=self.simulator.proposal_sampling, scorer=self.scorer)
        raw: list[np.ndarray] = []  # the v2 human filter scores a second batch: keep the first's progress
        score_proposals = self.scorer.score_proposals

        def capture(*args, **kw):
            result = score_proposals(*args, **kw)
            raw.append(np.array(self.scorer._progress_raw, dtype=np.float64))
            return result

        self.scorer.score_proposals = capture
        try:
            if self.version == "v2":
                df, _ = nps.pdm_score(traffic_agents_policy=self.policy, **kwargs)
                row = df.iloc[0].to_dict()
                wm = np.asarray(row["weighted_metrics"], dtype=np.float64)[:4]
                wa = np.asarray(row["weighted_metrics_array"], dtype=np.float64)[:4]
                out = {k: float(v) for k, v in row.items() if np.isscalar(v) and not isinstance(v, str)}
                out["score"] = float(row["multiplicative_metrics_prod"]) * float((wm * wa).sum() / wa.sum())
            else:
                res = nps.pdm_score(**kwargs)
                out = {name: float(getattr(res, name)) for name in res.__dataclass_fields__}
        finally:
            del self.scorer.score_proposals
        out["progress_m"] = float(raw[0][1])
        return out


def transfuser_reference(frame_dicts: list[dict[str, Any]], sensor_blobs_path: str | Path, maps_root: str | Path,
                         *, cameras: bool = True, num_history_frames: int = 4, num_future_frames: int = 10,
                         wote_future_ego: np.ndarray | None = None, with_agent_input: bool = False) -> tuple:
    """NAVSIM's TransfuserFeatureBuilder features and TransfuserTargetBuilder targets of one scene (its window of
    frame dicts, history first), loading the current frame's LiDAR (and CAM_L0/F0/R0) from `sensor_blobs_path`.
    `maps_root` must be writable (see `writable_maps_root`); it is set as NUPLAN_MAPS_ROOT.

    With `wote_future_ego` (3,) (the sampled vocabulary entry's 4 s pose), the targets also hold WoTE's two
    maps composed as WoTE_targets.py does it on NAVSIM's builder: `wote_bev_semantic_map` (NAVSIM's map plus
    the 4 m x 2 m ego box at the origin, class 7) and `wote_fut_bev_semantic_map` (frame 11's boxes moved
    into the current frame with the logged 4 s pose, map at the current pose, ego box at `wote_future_ego`).

    Returns:
        (features, targets): NAVSIM's dicts of torch tensors (camera_feature, lidar_feature, status_feature;
        trajectory, agent_states, agent_labels, bev_semantic_map[, the two WoTE maps]); with
        `with_agent_input`, (features, targets, the scene's AgentInput).
    """
    os.environ["NUPLAN_MAPS_ROOT"] = str(maps_root)
    from navsim.agents.transfuser.transfuser_config import TransfuserConfig
    from navsim.agents.transfuser.transfuser_features import TransfuserFeatureBuilder, TransfuserTargetBuilder
    from navsim.common.dataclasses import Scene, SensorConfig
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    current = [num_history_frames - 1]
    cams = current if cameras else False
    sensors = SensorConfig(cam_f0=cams, cam_l0=cams, cam_l1=False, cam_l2=False, cam_r0=cams, cam_r1=False,
                           cam_r2=False, cam_b0=False, lidar_pc=current)
    scene = Scene.from_scene_dict_list(frame_dicts, Path(sensor_blobs_path), num_history_frames=num_history_frames,
                                       num_future_frames=num_future_frames, sensor_config=sensors)
    # NAVSIM reads NUPLAN_MAPS_ROOT once at import: bind this scene to the maps root asked for
    from nuplan.common.maps.nuplan_map.map_factory import get_maps_api
    scene = dataclasses.replace(scene, map_api=get_maps_api(str(maps_root), MAP_VERSION,
                                                            scene.scene_metadata.map_name))
    config = TransfuserConfig()
    agent_input = scene.get_agent_input()
    builder = TransfuserFeatureBuilder(config)
    features: dict[str, Any] = {"lidar_feature": builder._get_lidar_feature(agent_input)}
    if cameras:
        features = builder.compute_features(agent_input)
    else:  # compute_features always builds the camera input; build the other two the same way it does
        import torch
        status = agent_input.ego_statuses[-1]
        features["status_feature"] = torch.concatenate([
            torch.tensor(status.driving_command, dtype=torch.float32),
            torch.tensor(status.ego_velocity, dtype=torch.float32),
            torch.tensor(status.ego_acceleration, dtype=torch.float32)])
    target_builder = TransfuserTargetBuilder(TrajectorySampling(time_horizon=4, interval_length=0.5), config)
    targets = target_builder.compute_targets(scene)
    if wote_future_ego is not None:
        targets.update(_wote_maps(scene, target_builder, targets, np.asarray(wote_future_ego, dtype=np.float64),
                                  num_history_frames))
    return (features, targets, agent_input) if with_agent_input else (features, targets)


def _wote_maps(scene, builder, targets, future_ego: np.ndarray, num_history_frames: int) -> dict[str, Any]:
    """WoTE's current and future BEV maps (WoTE_targets.py's recipe) on NAVSIM's TransFuser target builder."""
    import copy

    import cv2
    import torch
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.state_representation import StateSE2

    def with_ego(bev: torch.Tensor, x: float, y: float, heading: float) -> torch.Tensor:
        mask = np.zeros(builder._config.bev_semantic_frame[::-1], dtype=np.uint8)
        box = OrientedBox(StateSE2(x, y, heading), 4.0, 2.0, 1.8)
        pts = builder._coords_to_pixel(np.array(box.geometry.exterior.coords).reshape((-1, 1, 2)))
        cv2.fillPoly(mask, [pts], color=255)
        out = bev.clone()
        out[torch.from_numpy(np.ascontiguousarray(np.rot90(mask)[::-1] > 0))] = 7
        return out

    current = num_history_frames - 1
    ego_pose = StateSE2(*scene.frames[current].ego_status.ego_pose)
    dx, dy, dth = targets["trajectory"].numpy()[7]
    fut = copy.deepcopy(scene.frames[current + 8].annotations)
    rot = np.array([[np.cos(dth), -np.sin(dth)], [np.sin(dth), np.cos(dth)]])
    boxes = fut.boxes.copy()
    boxes[:, :2] = fut.boxes[:, :2] @ rot.T + np.array([dx, dy])
    boxes[:, 6] = fut.boxes[:, 6] + dth
    fut.boxes = boxes
    fut_bev = builder._compute_bev_semantic_map(fut, scene.map_api, ego_pose)
    return {"wote_bev_semantic_map": with_ego(targets["bev_semantic_map"], 0.0, 0.0, 0.0),
            "wote_fut_bev_semantic_map": with_ego(fut_bev, *future_ego)}
