"""The NAVSIM adapter's planner inputs, noise seeds and plans equal `cddrive eval`'s, without NAVSIM installed.

An AgentInput stand-in is built from the fixture world's log frames and sensor files the way NAVSIM's
`AgentInput.from_scene_dict_list` loads them (ego status: `ego_dynamic_state[:2]` / `[2:]` as float32 and
`driving_command`; the current frame's LiDAR point cloud; CAM_L0 / CAM_F0 / CAM_R0 as decoded JPEG arrays),
then turned into PlannerInputs by `planner_inputs_from_agent_input`, as `navsim_agent.CdDriveAgent` does. A
row of the feature store (`collate_features`, what `cddrive eval` plans) must give the same tensors bit for
bit, the same `input_seeds`, and through a tiny CdDrive the same plan. The comparison with NAVSIM's own
AgentInput is `tests/features/test_parity_navsim.py` and `tests/evaluate/test_navsim_agent.py` (-m navsim).
"""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from feature_world import SERIAL, TOKENS, make_world
from pipelines.evaluate.agents import PlannerAgent, SceneBatch
from pipelines.features import builders as b
from pipelines.features.config import FeatureConfig
from pipelines.features.dataset import FeatureDataset, collate_features
from pipelines.features.navsim_inputs import planner_inputs_from_agent_input
from pipelines.features.stage import FeatureStageConfig, cache_features
from pipelines.planner.model import build_model
from pipelines.planner.planner import Planner, input_seeds
from pipelines.scenes.logs import read_log
from pipelines.scenes.pcd import read_pcd
from pipelines.train.config import resolve_train_config
from pipelines.train.presets import preset
from pipelines.train.toy import tiny_train_overrides


def _write_textured_cameras(root, log, tokens) -> None:
    from PIL import Image
    rng = np.random.default_rng(0)
    for fr in log.frames:
        if fr.token in tokens:
            for k, name in enumerate(b.CAMERA_ORDER):
                img = rng.integers(0, 256, b.RAW_CAMERA_SHAPE, dtype=np.uint8)
                img[:, :, k] //= 2
                path = root / "sensor_blobs" / "mini" / fr.cameras[name].data_path
                path.parent.mkdir(parents=True, exist_ok=True)
                Image.fromarray(img).save(path, quality=85)


def _agent_input(root, frames, current: int, cameras: bool):
    """The AgentInput fields the adapter reads, loaded as NAVSIM loads them (history up to `current`)."""
    from PIL import Image
    blobs = root / "sensor_blobs" / "mini"
    history = frames[current - 3:current + 1]
    statuses = [SimpleNamespace(ego_velocity=np.array(f.ego_dynamic_state[:2], dtype=np.float32),
                                ego_acceleration=np.array(f.ego_dynamic_state[2:], dtype=np.float32),
                                driving_command=f.driving_command) for f in history]
    lidars = [SimpleNamespace(lidar_pc=None) for _ in history[:-1]] + \
        [SimpleNamespace(lidar_pc=read_pcd(blobs / history[-1].lidar_path))]
    cams = SimpleNamespace(**{name.lower(): SimpleNamespace(
        image=np.array(Image.open(blobs / history[-1].cameras[name].data_path)) if cameras else None)
        for name in b.CAMERA_ORDER})
    return SimpleNamespace(ego_statuses=statuses, lidars=lidars, cameras=[None] * 3 + [cams])


def _tiny_planner(vocab: np.ndarray, camera: bool) -> Planner:
    """An untrained tiny CdDrive over the store's vocabulary (its weights do not matter for equality)."""
    cfg = resolve_train_config(preset("synth-small"), tiny_train_overrides()).model
    cfg = replace(cfg, vocab_size=len(vocab), use_camera=camera)
    torch.manual_seed(0)
    return Planner(build_model(cfg, torch.as_tensor(vocab, dtype=torch.float32)), cfg)


@pytest.mark.parametrize("cameras", [False, True])
def test_adapter_inputs_seeds_and_plans_equal_the_feature_stores(world, fixture_root, tmp_path, cameras):
    _, _, maps, targets, vocab = world
    split = make_world(tmp_path, fixture_root)
    log_path = next(split.log_dir.glob("*.pkl"))
    log = read_log(log_path)
    if cameras:
        _write_textured_cameras(tmp_path, log, TOKENS)
    cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "features",
                   FeatureStageConfig(features=FeatureConfig(cameras="on" if cameras else "off")), SERIAL)
    ds = FeatureDataset(tmp_path / "features")
    store = collate_features([ds[i] for i in range(len(ds))])          # the batch `cddrive eval` plans
    assert (store.inputs.camera is not None) == cameras and len(ds) == len(TOKENS)
    agent = PlannerAgent(_tiny_planner(vocab, cameras))
    assert agent.uses_camera == cameras
    planned = agent.plan(SceneBatch(tuple(ds.tokens), None, store.inputs))
    seeds = input_seeds(store.inputs, camera=cameras)
    index = {f.token: i for i, f in enumerate(log.frames)}
    for row, token in enumerate(ds.tokens):
        adapter = planner_inputs_from_agent_input(_agent_input(tmp_path, log.frames, index[token], cameras),
                                                  cameras=agent.uses_camera)
        assert torch.equal(adapter.status, store.inputs.status[row:row + 1]), token
        assert torch.equal(adapter.lidar, store.inputs.lidar[row:row + 1]), token
        if cameras:
            assert torch.equal(adapter.camera, store.inputs.camera[row:row + 1]), token
        else:
            assert adapter.camera is None
        assert input_seeds(adapter, camera=cameras).tolist() == [int(seeds[row])], token
        one = agent.plan(SceneBatch(("agent-input",), None, adapter))    # what compute_trajectory plans
        for name in ("trajectory", "selected", "candidates", "score", "sub_scores"):
            assert torch.equal(getattr(one, name)[0], getattr(planned, name)[row]), (token, name)
