"""A tiny synthetic world shared by the evaluation tests: 4 logs, 2 of them in synth_test (10 scenes)."""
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
