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
