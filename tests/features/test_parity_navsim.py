"""Parity of the feature store with NAVSIM's own TransFuser builders (main @ 0a380a9), on the fixture (with
LiDAR and camera files written here) and on synthetic-world scenes (LiDAR from the synthetic caster).

Needs `navsim` importable (run `pytest -m navsim tests/features` in an environment where upstream NAVSIM and
nuplan-devkit are installed beside cddrive); skipped otherwise. Compared per scene: camera
tensor, LiDAR histogram, status vector (of the store and of the NAVSIM adapter's PlannerInputs built from
NAVSIM's own AgentInput), trajectory, agent states and labels (all identical), and the BEV
semantic map (classes 0-6; pixels under WoTE's ego box, class 7, are not in NAVSIM's map and are left out),
and WoTE's two 8-class maps (current with the ego box, future of the sampled entry) composed from NAVSIM's
builder the way WoTE_targets.py composes them (every pixel).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from feature_world import SERIAL, TOKENS, make_world, vocabulary
from pipelines.features.config import FeatureConfig
from pipelines.features.dataset import FeatureDataset, collate_features
from pipelines.features.navsim_inputs import planner_inputs_from_agent_input
from pipelines.features.stage import FeatureStageConfig, cache_features

pytestmark = pytest.mark.navsim


@pytest.fixture(scope="module")
def maps(fixture_root):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    from pipelines.pdm.navsim_reference import navsim_version, writable_maps_root
    if navsim_version() != "v2":
        pytest.skip("the TransFuser builders are compared against navsim main (v2)")
    return writable_maps_root(fixture_root / "maps")


def _textured_cameras(root, log, tokens):
    from PIL import Image
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:1080, 0:1920]
    for fr in log.frames:
        if fr.token not in tokens:
            continue
        for k, name in enumerate(("CAM_L0", "CAM_F0", "CAM_R0")):
            img = np.stack([(xx * (k + 1) // 7) % 256, (yy // 3) % 256, (xx + yy) % 256], -1).astype(np.int64)
            img = np.clip(img + rng.integers(-30, 30, img.shape), 0, 255).astype(np.uint8)
            path = root / "sensor_blobs" / "mini" / fr.cameras[name].data_path
            path.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray(img).save(path, quality=85)


def _compare(store_dir, data_root, split, maps_root, cameras, vocab):
    from pipelines.pdm.navsim_reference import transfuser_reference
    from pipelines.scenes.logs import load_frame_dicts
    ds = FeatureDataset(store_dir)
    where = {t: i for i, t in enumerate(ds.tokens)}
    report = {"scenes": 0, "bev_pixels_compared": 0, "bev_mismatches": 0, "wote_bev_mismatches": 0,
              "wote_future_bev_mismatches": 0}
    for log_path in sorted(split.log_dir.glob("*.pkl")):
        frames = load_frame_dicts(log_path)
        for start in range(len(frames) - 13):
            token = frames[start + 3]["token"]
            if token not in where:
                continue
            anchor = vocab[ds[where[token]].future_anchor, 7]
            feats, targets, agent_input = transfuser_reference(frames[start:start + 14], data_root / "sensor_blobs" /
                                                               split.data_split, maps_root, cameras=cameras,
                                                               wote_future_ego=anchor, with_agent_input=True)
            batch = collate_features([ds[where[token]]])
            # the NAVSIM adapter's inputs (built from NAVSIM's AgentInput) and the store's are NAVSIM's tensors
            adapter = planner_inputs_from_agent_input(agent_input, cameras=cameras)
            for inputs in (batch.inputs, adapter):
                assert torch.equal(inputs.lidar[0], feats["lidar_feature"]), token
                assert torch.equal(inputs.status[0], feats["status_feature"]), token
                if cameras:
                    assert torch.equal(inputs.camera[0], feats["camera_feature"]), token
            np.testing.assert_array_equal(ds[where[token]].trajectory, targets["trajectory"].numpy(), err_msg=token)
            assert torch.equal(batch.targets.agent_states[0], targets["agent_states"]), token
            assert torch.equal(batch.targets.agent_valid[0], targets["agent_labels"]), token
            ours = batch.targets.bev_semantic[0]
            theirs = targets["bev_semantic_map"].to(torch.int64)
            keep = ours != 7
            report["scenes"] += 1
            report["bev_pixels_compared"] += int(keep.sum())
            report["bev_mismatches"] += int(((ours != theirs) & keep).sum())
            # WoTE's 8-class maps, composed on NAVSIM's builder as WoTE_targets.py does: every pixel
            report["wote_bev_mismatches"] += int((ours != targets["wote_bev_semantic_map"].to(torch.int64)).sum())
            report["wote_future_bev_mismatches"] += int((batch.targets.future_bev_semantic[0] !=
                                                         targets["wote_fut_bev_semantic_map"].to(torch.int64)).sum())
    return report


def test_fixture_scenes_identical_to_navsim(world, maps, fixture_root, tmp_path):
    from pipelines.scenes.logs import read_log
    _, _, _, targets, vocab = world
    split = make_world(tmp_path, fixture_root)
    _textured_cameras(tmp_path, read_log(next(split.log_dir.glob("*.pkl"))), TOKENS)
    cache_features(split, tmp_path, maps, targets, vocab, tmp_path / "features",
                   FeatureStageConfig(features=FeatureConfig(cameras="on")), SERIAL)
    report = _compare(tmp_path / "features", tmp_path, split, maps, cameras=True, vocab=vocab)
    print("fixture parity:", report)
    assert report["scenes"] == len(TOKENS)
    assert report["bev_mismatches"] == report["wote_bev_mismatches"] == report["wote_future_bev_mismatches"] == 0


def test_synthetic_scenes_identical_to_navsim(maps, tmp_path):
    from pipelines.core.executors import ExecutorConfig
    from pipelines.pdm import stages
    from pipelines.pdm.navsim_reference import writable_maps_root
    from pipelines.scenes.filters import SceneFilter, Split
    from pipelines.synth.stage import SynthConfig, generate_world
    root = tmp_path / "world"
    generate_world(SynthConfig(logs=2, frames_per_log=30, maps=1, seed=11, lidar=True, test_fraction=0.0), root,
                   ExecutorConfig(kind="serial"))
    split = Split("synth", "synth", root / "navsim_logs" / "synth", SceneFilter(frame_interval=4), "test")
    synth_maps = writable_maps_root(root / "maps")
    stages.cache_metrics(split, synth_maps, root / "cache", vocabulary(), root / "targets",
                         stages.MetricCacheStageConfig("v2"), SERIAL)
    cache_features(split, root, synth_maps, root / "targets", vocabulary(), root / "features",
                   FeatureStageConfig(features=FeatureConfig(cameras="off")), SERIAL)
    report = _compare(root / "features", root, split, synth_maps, cameras=False, vocab=vocabulary())
    print("synthetic parity:", report)
    assert report["scenes"] >= 4
    assert report["bev_mismatches"] == report["wote_bev_mismatches"] == report["wote_future_bev_mismatches"] == 0
