"""Online PDM targets: the pool scores refined candidates exactly as the scorer does; training uses them."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pdm"))
from scenes import SceneSpec, make_context, straight_poses  # noqa: E402

from pipelines.pdm import store  # noqa: E402
from pipelines.pdm.config import get_config  # noqa: E402
from pipelines.pdm.scorer import score_trajectories  # noqa: E402
from pipelines.planner.config import metric_names_for  # noqa: E402
from pipelines.train.config import resolve_train_config  # noqa: E402
from pipelines.train.data import TrainData  # noqa: E402
from pipelines.train.loop import train  # noqa: E402
from pipelines.train.online_targets import OnlineScorer  # noqa: E402
from pipelines.train.presets import preset  # noqa: E402
from pipelines.train.toy import tiny_train_overrides, toy_data  # noqa: E402


def _cache(tmp_path, tokens):
    ctxs = [make_context(SceneSpec(token=t, speed_mps=4.0 + i)) for i, t in enumerate(tokens)]
    store.write_shard(tmp_path / "cache", "log_a", ctxs)
    store.write_cache_manifest(tmp_path / "cache", "v2", None, pdm_closed_memory="navsim")
    return tmp_path / "cache", ctxs


def test_pool_scores_like_the_scorer_and_masks_unknown_scenes(tmp_path):
    cache, ctxs = _cache(tmp_path, ["s0", "s1"])
    names = metric_names_for("v2")
    poses = torch.from_numpy(np.stack([np.stack([straight_poses(v, 8, 0.5), straight_poses(v, 8, 0.5, y=3.0)])
                                       for v in (3.0, 6.0, 9.0)])).float()          # (3 scenes, 2 cands, 8, 3)
    scorer = OnlineScorer(str(cache), "v2", names, 0.5, workers=1)
    try:
        targets, valid = scorer.submit(("s0", "s1", "unknown"), poses).result()
    finally:
        scorer.close()
    assert valid.all(1).tolist() == [True, True, False] and tuple(targets.shape) == (3, 2, len(names))
    for i, ctx in enumerate(ctxs):
        sub = score_trajectories(ctx, poses[i].double().numpy(), 0.5, get_config("v2"), human_filter=False).as_dict()
        want = np.stack([sub[n] for n in names], axis=1)
        np.testing.assert_allclose(targets[i].numpy(), want, rtol=1e-6)


def test_training_with_online_targets_runs(tmp_path):
    d = toy_data(8, 0, 16)
    cache, _ = _cache(tmp_path, [f"toy{i:06d}" for i in range(8)])
    names = metric_names_for("v2")
    m = len(names)

    class V2(torch.utils.data.Dataset):  # the toy scenes with v2-shaped targets
        def __len__(self):
            return 8

        def __getitem__(self, i):
            item = d.train[i]
            pdm = item.targets.pdm[..., :1].expand(-1, -1, m).contiguous()
            from dataclasses import replace
            return replace(item, targets=replace(item.targets, pdm=pdm))
    data = TrainData(V2(), None, d.collate, d.vocabulary, names, "v2", has_camera=False, metric_cache=str(cache))
    cfg = resolve_train_config(preset("synth-small"), tiny_train_overrides(
        epochs=1, batch_size=4, sim_targets="vocab+refined", online_workers=1, plot_every_epochs=-1))
    res = train(cfg, data, tmp_path / "run")
    assert res.steps == 2
