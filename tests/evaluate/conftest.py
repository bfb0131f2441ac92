"""A tiny synthetic world shared by the evaluation tests: 4 logs, 2 of them in synth_test (10 scenes); a tiny
CdDrive checkpoint trained for a few steps on the toy task."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_doubles import SERIAL  # noqa: E402
from pipelines.scenes.filters import resolve_split  # noqa: E402
from pipelines.synth.stage import SynthConfig, generate_world  # noqa: E402


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("eval_world")
    generate_world(SynthConfig(logs=4, frames_per_log=18, maps=1, seed=5, lidar=False, cameras="none",
                               nav_splits=False, test_fraction=0.5), root, SERIAL)
    return root


@pytest.fixture(scope="session")
def test_split(world):
    return resolve_split("synth_test", world)


@pytest.fixture(scope="session")
def caches(world, tmp_path_factory):
    """Metric-cache directories per version (built by the first eval that uses them, then reused)."""
    base = tmp_path_factory.mktemp("caches")
    return {"v1": base / "v1", "v2": base / "v2"}


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """last.pt of the tiny CdDrive (pipelines.train.toy.TINY_MODEL, K = 16, v1-like targets) trained for 4 steps
    on the toy task: a real network whose diffusion refiner, scorer and heads all run."""
    from pipelines.train.config import resolve_train_config
    from pipelines.train.loop import train
    from pipelines.train.presets import preset
    from pipelines.train.toy import tiny_train_overrides, toy_data
    run = tmp_path_factory.mktemp("tiny_run")
    cfg = resolve_train_config(preset("synth-small"), tiny_train_overrides(epochs=1, max_steps=4, plot_every_epochs=-1))
    train(cfg, toy_data(32, 0, 16), run)
    return run / "last.pt"
