"""Shared pytest fixtures."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FIXTURE_CANDIDATES = [
    Path(os.environ["CDDRIVE_FIXTURE_ROOT"]) if os.environ.get("CDDRIVE_FIXTURE_ROOT") else None,
    REPO.parent / "shared" / "fixtures" / "navsim-mini",
]


@pytest.fixture(scope="session")
def fixture_root() -> Path:
    """The navsim-mini fixture tree (maps/ and navsim_logs/mini/); skips the test when it is absent."""
    for cand in FIXTURE_CANDIDATES:
        if cand is not None and (cand / "maps").is_dir():
            return cand
    pytest.skip("navsim-mini fixture not found (set CDDRIVE_FIXTURE_ROOT)")


@pytest.fixture(autouse=True, scope="session")
def _cache_root(tmp_path_factory):
    """Commands keep shared caches (the metric cache) under $CDDRIVE_CACHE_ROOT: tests use a temporary one."""
    old = os.environ.get("CDDRIVE_CACHE_ROOT")
    os.environ["CDDRIVE_CACHE_ROOT"] = str(tmp_path_factory.mktemp("cddrive_cache"))
    yield
    if old is None:
        os.environ.pop("CDDRIVE_CACHE_ROOT", None)
    else:
        os.environ["CDDRIVE_CACHE_ROOT"] = old
