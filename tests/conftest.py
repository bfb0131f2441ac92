"""Shared pytest fixtures."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
#: The navsim-mini fixture, part of the repository (a copy of the project's shared fixture, with its README
#: listing what upstream NAVSIM returned on it), so that a fresh clone runs every fixture test.
FIXTURE_ROOT = REPO / "tests" / "data" / "navsim-mini"


@pytest.fixture(scope="session")
def fixture_root() -> Path:
    """The navsim-mini fixture tree (maps/ and navsim_logs/mini/) inside the repository."""
    if not (FIXTURE_ROOT / "maps").is_dir():
        pytest.fail(f"{FIXTURE_ROOT} is missing: it is part of the repository (restore it with git checkout)")
    return FIXTURE_ROOT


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
