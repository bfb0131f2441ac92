"""CdDrive's CPU recipe: a TransFuser trunk loaded, frozen and cached; the anchor subset of training.

What could be false: the frozen trunk drifts (BatchNorm statistics, optimiser weight decay), the cached trunk
differs from the live one, the anchor subset changes the loss, a cache or run of another trunk / store /
vocabulary is used silently.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipelines.core.errors import ConfigError, ManifestMismatchError
from pipelines.planner.config import PlannerConfig
from pipelines.planner.losses import compute_losses
from pipelines.planner.model import CdDrive, trajectory_distance
from pipelines.planner.planner import Planner
from pipelines.train.config import resolve_train_config
from pipelines.train.loop import train
from pipelines.train.perception_cache import (cache_key, collate_cached, freeze_trunk, load_trunk, open_cache,
                                              perception_cache, trunk_hash, trunk_state)
from pipelines.train.presets import preset
from pipelines.train.toy import TINY_MODEL, tiny_train_overrides, toy_data


def cfg_of(model=None, **over):
    return resolve_train_config(preset("synth-small"), tiny_train_overrides(
        plot_every_epochs=-1, model={**TINY_MODEL, **(model or {})}, **over))


def steps(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["kind"] == "step"]


@pytest.fixture(scope="module")
def data():
    return toy_data(32, 8, 16)


@pytest.fixture(scope="module")
def tf_run(tmp_path_factory, data):
    torch.set_num_threads(1)
    run = tmp_path_factory.mktemp("tf") / "run"
    train(cfg_of({"kind": "transfuser"}, epochs=6, batch_size=8, lr=1e-2), data, run)
    return run


def test_transfuser_loss_falls_on_the_toy_task(tf_run):
    rows = steps(tf_run)
    first = np.mean([r["loss_traj"] for r in rows[:3]])
    last = np.mean([r["loss_traj"] for r in rows[-3:]])
    assert last < 0.8 * first
    assert all(r["loss_im"] == 0.0 and r["loss_sim"] == 0.0 for r in rows)


def test_frozen_run_keeps_the_trunk_bit_identical_and_trains_the_heads(tmp_path, tf_run, data):
    torch.set_num_threads(1)
    cfg = cfg_of({"train_anchors": 4}, epochs=3, batch_size=8, init_perception=str(tf_run),
                 freeze_perception=True, perception_cache=str(tmp_path / "cache"))
    train(cfg, data, tmp_path / "cd")
    tf, cd = Planner.load(tf_run).model, Planner.load(tmp_path / "cd").model
    assert trunk_hash(cd) == trunk_hash(tf)
    for key, value in trunk_state(tf).items():
        assert torch.equal(value, trunk_state(cd)[key]), key            # BatchNorm buffers included
    rows = steps(tmp_path / "cd")
    assert rows[-1]["loss_agent"] == 0.0                                   # a frozen agent head is not trained
    assert np.mean([r["loss_traj"] for r in rows[-3:]]) < np.mean([r["loss_traj"] for r in rows[:3]])
    manifest = json.loads((tmp_path / "cd" / "manifest.json").read_text())
    assert manifest["inputs"]["init_perception"]["trunk_sha256"] == trunk_hash(tf)
    assert len(list((tmp_path / "cache").iterdir())) == 1


def _tiny_cddrive(data, **model):
    cfg = replace(PlannerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in TINY_MODEL.items()}),
                  vocab_size=16, metric_names=tuple(data.metric_names), **model)
    torch.manual_seed(0)
    return CdDrive(cfg, torch.as_tensor(data.vocabulary)), cfg


def test_cached_trunk_gives_the_live_loss(tmp_path, tf_run, data):
    torch.set_num_threads(1)
    model, cfg = _tiny_cddrive(data)
    load_trunk(model, tf_run, cfg, data.manifest_hashes["vocabulary"], None)
    freeze_trunk(model)
    tokens = [f"toy{i:06d}" for i in range(len(data.train))]
    cache = perception_cache(model, data.train, data.collate, tokens, "toy", tmp_path)
    items = [(data.train[i], cache.rows(i)) for i in range(4)]
    cached = collate_cached(items, data.collate)
    model.train()
    losses = []
    for trunk in (None, cached.trunk):
        torch.manual_seed(3)
        out = model(cached.inputs, cached.targets, trunk=trunk)
        losses.append(compute_losses(out, cached.targets, cfg, model.vocabulary).total)
    assert torch.equal(losses[0], losses[1])


def test_anchor_subset_gives_the_full_loss_while_the_winner_is_inside(data):
    torch.set_num_threads(1)
    batch = data.collate([data.train[i] for i in range(6)])
    results = {}
    for m in (None, 12):
        model, cfg = _tiny_cddrive(data, train_anchors=m)
        model.train()
        torch.manual_seed(5)
        out = model(batch.inputs, batch.targets)
        results[m] = (compute_losses(out, batch.targets, cfg, model.vocabulary), out)
    full, sub = results[None][1], results[12][1]
    gt = batch.targets.trajectory
    winner = trajectory_distance(full.stages[-1], gt[:, None]).argmin(1)
    near = trajectory_distance(model.vocabulary[None], gt[:, None]).topk(12, largest=False).indices
    assert bool((near == winner[:, None]).any(1).all())                  # the premise holds on this batch
    assert sub.stages[-1].shape[1] == 12 + cfg.scorer_train_refined < 16 + 8
    for a, b in zip((results[None][0].traj, results[None][0].sim, results[None][0].im),
                    (results[12][0].traj, results[12][0].sim, results[12][0].im)):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
    assert torch.equal(full.anchor, sub.anchor)                           # the scorer saw the same candidates


def test_anchor_subset_needs_a_scorer_subset(data):
    model, cfg = _tiny_cddrive(data, train_anchors=4, scorer_train_refined=None)
    model.train()
    batch = data.collate([data.train[i] for i in range(2)])
    with pytest.raises(ConfigError, match="scorer_train_refined"):
        model(batch.inputs, batch.targets)


def test_a_run_of_another_trunk_config_or_vocabulary_is_refused(tf_run, data):
    model, cfg = _tiny_cddrive(data)
    with pytest.raises(ManifestMismatchError, match="d_model"):
        load_trunk(model, tf_run, replace(cfg, d_model=64), data.manifest_hashes["vocabulary"], None)
    with pytest.raises(ManifestMismatchError, match="vocabulary"):
        load_trunk(model, tf_run, cfg, "0" * 16, None)
    with pytest.raises(ManifestMismatchError, match="feature store"):
        load_trunk(model, tf_run, cfg, data.manifest_hashes["vocabulary"], "another-store")


def test_a_cache_of_another_trunk_or_store_is_refused(tmp_path, tf_run, data):
    model, cfg = _tiny_cddrive(data)
    load_trunk(model, tf_run, cfg, data.manifest_hashes["vocabulary"], None)
    tokens = [f"toy{i:06d}" for i in range(len(data.train))]
    cache = perception_cache(model, data.train, data.collate, tokens, "store-a", tmp_path)
    with pytest.raises(ManifestMismatchError, match="key"):             # another trunk or store: another key
        open_cache(cache.directory, cache_key(trunk_hash(model), "store-b", tokens), tokens)
    with pytest.raises(ManifestMismatchError, match="delete"):          # a stale scene list
        open_cache(cache.directory, cache_key(trunk_hash(model), "store-a", tokens[:-1]), tokens[:-1])
    np.save(cache.directory / "tokens.npy", np.zeros((3, 2), np.float32))
    with pytest.raises(Exception, match="tokens.npy"):
        open_cache(cache.directory, cache.key, tokens)


def test_freeze_needs_a_trained_trunk():
    with pytest.raises(ConfigError, match="init-perception"):
        cfg_of(freeze_perception=True)
