"""The feature tests' shared world (helpers in feature_world.py)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from feature_world import SERIAL, make_world, vocabulary  # noqa: E402
from pipelines.pdm import stages  # noqa: E402


@pytest.fixture(scope="module")
def world(fixture_root, tmp_path_factory):
    """(data root, split, maps root, targets dir, vocabulary)."""
    root = tmp_path_factory.mktemp("featworld")
    split = make_world(root, fixture_root)
    targets = root / "targets"
    stages.cache_metrics(split, fixture_root / "maps", root / "cache", vocabulary(), targets,
                         stages.MetricCacheStageConfig("v2"), SERIAL)
    return root, split, fixture_root / "maps", targets, vocabulary()
