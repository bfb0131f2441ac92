"""End-to-end training on the toy task: the loss decreases, resume equals an uninterrupted run, bad input."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.core.errors import ConfigError, DataFormatError, ManifestMismatchError
from pipelines.features.batch import FeatureBatch, PlannerInputs
from pipelines.planner.planner import Planner
from pipelines.train.config import resolve_train_config
from pipelines.train.data import TrainData
from pipelines.train.loop import NonFiniteLossError, lr_factor, train
from pipelines.train.presets import preset
from pipelines.train.toy import tiny_train_overrides, toy_data


def cfg_of(**over):
    return resolve_train_config(preset("synth-small"), tiny_train_overrides(**{"plot_every_epochs": -1, **over}))


def step_losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if r["kind"] == "step"}


@pytest.fixture(scope="module")
def data():
    return toy_data(16, 4, 16)


def test_tiny_training_loss_decreases(tmp_path):
    torch.set_num_threads(1)
    d = toy_data(32, 8, 16)
    res = train(cfg_of(epochs=4, batch_size=8), d, tmp_path / "run")
    losses = step_losses(tmp_path / "run")
    assert res.steps == 16 and len(losses) == 16
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    rows = {r["step"]: r for r in rows if r["kind"] == "step"}
    mean = lambda key, steps: np.mean([rows[s][key] for s in steps])  # noqa: E731
    assert mean("loss", (14, 15, 16)) < 0.92 * mean("loss", (1, 2, 3))
    for key in ("loss_bev", "loss_sim", "loss_agent"):
        assert mean(key, (14, 15, 16)) < 0.9 * mean(key, (1, 2, 3)), key
    run = tmp_path / "run"
    for name in ("last.pt", "config.json", "manifest.json", "metrics.csv", "loss_curves.png"):
        assert (run / name).is_file(), name
    assert res.last_validation["val_min_ade_refined"] is not None and res.last_validation["val_scenes"] == 8
    planner = Planner.load(run)
    b = d.collate([d.val[i] for i in range(3)])
    out = planner.plan(b.inputs)
    assert tuple(out.trajectory.shape) == (3, 8, 3) and out.candidates.shape[1] == 32


def test_resume_after_interrupt_and_after_kill_equals_uninterrupted(tmp_path, data):
    torch.set_num_threads(1)
    cfg = cfg_of(epochs=2, batch_size=8, keep_epoch_checkpoints=True)   # 2 steps per epoch
    full = train(cfg, data, tmp_path / "full")
    ref = step_losses(tmp_path / "full")
    assert full.steps == 4

    def stop_at_3(step, flag):
        if step == 3:
            flag.request()                                              # what the first Ctrl-C does
    part = train(cfg, data, tmp_path / "cut", on_step=stop_at_3)
    assert part.interrupted and part.steps == 3
    with pytest.raises(ConfigError, match="--resume"):
        train(cfg, data, tmp_path / "cut")
    train(cfg, data, tmp_path / "cut", resume=True)
    assert step_losses(tmp_path / "cut") == ref

    # a kill after epoch 1 (last.pt of epoch 1, metrics rows of steps 3-4 already written): same curve again
    killed = tmp_path / "killed"
    shutil.copytree(tmp_path / "cut", killed)
    shutil.copy(killed / "epoch-0001.pt", killed / "last.pt")
    train(cfg, data, killed, resume=True)
    assert step_losses(killed) == ref
    a, b = Planner.load(tmp_path / "full").model.state_dict(), Planner.load(killed).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_another_config_or_vocabulary_and_corrupt_files(tmp_path, data):
    cfg = cfg_of(epochs=1, batch_size=8, max_steps=1)
    train(cfg, data, tmp_path / "r")
    with pytest.raises(ManifestMismatchError, match="another training config"):
        train(cfg_of(epochs=1, batch_size=8, max_steps=1, lr=1e-3), data, tmp_path / "r", resume=True)
    train(cfg_of(epochs=1, batch_size=8, max_steps=2, device="cpu"), data, tmp_path / "r", resume=True)  # run-only
    other = toy_data(16, 4, 16)
    other = TrainData(other.train, other.val, other.collate, other.vocabulary + 1.0, other.metric_names, "v1",
                      has_camera=False)
    with pytest.raises(ManifestMismatchError, match="vocabulary"):
        train(cfg, other, tmp_path / "r", resume=True)
    (tmp_path / "r" / "last.pt").write_bytes((tmp_path / "r" / "last.pt").read_bytes()[:1000])
    with pytest.raises(DataFormatError, match="truncated or corrupt"):
        train(cfg, data, tmp_path / "r", resume=True)
    with pytest.raises(DataFormatError):
        Planner.load(tmp_path / "r" / "last.pt")


class _Poisoned(torch.utils.data.Dataset):
    def __init__(self, base, bad: int):
        self.base, self.bad = base, bad

    def __len__(self):
        return len(self.base)

    def __getitem__(self, i):
        item = self.base[i]
        if i == self.bad:
            lidar = item.inputs.lidar.clone()
            lidar[0, 0, 0, 0] = float("nan")
            item = FeatureBatch(item.tokens, PlannerInputs(item.inputs.camera, lidar, item.inputs.status), item.targets)
        return item


def test_non_finite_loss_names_step_and_tokens_and_keeps_checkpoint(tmp_path, data):
    cfg = cfg_of(epochs=2, batch_size=16)                 # one step per epoch: epoch 1 is clean
    poisoned = TrainData(_Poisoned(data.train, 5), data.val, data.collate, data.vocabulary, data.metric_names, "v1",
                         has_camera=False)
    calls = {"n": 0}

    class Once(torch.utils.data.Dataset):  # clean in epoch 1, poisoned afterwards
        def __len__(self):
            return len(data.train)

        def __getitem__(self, i):
            calls["n"] += 1
            return (data.train if calls["n"] <= 16 else poisoned.train)[i]
    d = TrainData(Once(), data.val, data.collate, data.vocabulary, data.metric_names, "v1", has_camera=False)
    with pytest.raises(NonFiniteLossError, match="step 2") as exc:
        train(cfg, d, tmp_path / "nan")
    assert "toy000005" in str(exc.value)
    ckpt = torch.load(tmp_path / "nan" / "last.pt", weights_only=False)
    assert ckpt["position"]["step"] == 1


def test_config_errors(tmp_path, data):
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("fast")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA"):
            train(cfg_of(device="cuda"), data, tmp_path / "c")
    with pytest.raises(ConfigError, match="camera"):
        train(resolve_train_config(preset("synth-small"), tiny_train_overrides(model={"use_camera": True})), data,
              tmp_path / "c2")
    with pytest.raises(ConfigError, match="model.candidate_set"):
        cfg_of(model={"candidate_set": "all"})


def test_schedule_warmup_then_cosine():
    cfg = cfg_of(epochs=10, warmup_epochs=2.0, lr=1e-4, min_lr=0.0)
    f = [lr_factor(s, cfg, 10) for s in range(100)]
    assert f[0] == pytest.approx(0.05) and f[19] == pytest.approx(1.0)
    assert f[20] == pytest.approx(1.0) and f[60] == pytest.approx(0.5) and f[99] < 0.001


def test_ego_status_mlp_trains_and_plans(tmp_path, data):
    cfg = resolve_train_config(preset("ego-status-mlp"), {"epochs": 3, "batch_size": 8, "num_workers": 0, "lr": 1e-3})
    res = train(cfg, data, tmp_path / "mlp")
    losses = step_losses(tmp_path / "mlp")
    assert res.steps == 6 and losses[6] < losses[1]
    out = Planner.load(tmp_path / "mlp").plan(data.collate([data.val[0]]).inputs)
    assert tuple(out.candidates.shape) == (1, 1, 8, 3) and out.metric_names == ()
