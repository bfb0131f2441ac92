"""benchmarks/expert_quality.py's EP-loss attribution: the shares of each scene's 1 - EP add up to the mean EP
lost, they go to the reasons the expert actually had, and a world built from another config is refused."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from pipelines.core.executors import ExecutorConfig
from pipelines.scenes.logs import list_logs, read_log
from pipelines.synth.stage import SynthConfig, generate_world

ROOT = Path(__file__).resolve().parents[2]


def _benchmark():
    spec = importlib.util.spec_from_file_location("expert_quality", ROOT / "benchmarks" / "expert_quality.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("eq")
    cfg = SynthConfig(logs=2, frames_per_log=16, seed=5, lidar=False, cameras="none", test_fraction=0.0,
                      nav_splits=False)
    generate_world(cfg, d / "root", ExecutorConfig(kind="serial"))
    return d


def test_ep_loss_shares_add_up_to_the_ep_lost(world):
    eq = _benchmark()
    rng = np.random.default_rng(0)
    rows = [{"token": f.token, "ego_progress": float(rng.uniform(0.0, 1.0))}
            for p in list_logs(world / "root" / "navsim_logs" / "synth") for f in read_log(p).frames[3:-10]]
    out = eq.ep_loss_by_reason(world, rows, 2, 16, 5)
    assert sum(out.values()) == pytest.approx(np.mean([1.0 - r["ego_progress"] for r in rows]), rel=1e-9)
    assert all(v > 0.0 for v in out.values()) and set(out) <= {
        "free", "curve", "red", "amber", "junction_busy", "exit_blocked", "yield", "crosswalk"} | {
        k for k in out if k.startswith("lead_")}
    perfect = eq.ep_loss_by_reason(world, [dict(r, ego_progress=1.0) for r in rows], 2, 16, 5)
    assert sum(perfect.values()) == 0.0


def test_ep_loss_refuses_a_world_of_another_config(world):
    eq = _benchmark()
    rows = [{"token": f.token, "ego_progress": 0.5}
            for p in list_logs(world / "root" / "navsim_logs" / "synth") for f in read_log(p).frames]
    with pytest.raises(SystemExit, match="differs"):
        eq.ep_loss_by_reason(world, rows, 2, 16, 6)
