"""The fixture scenes scored end to end (our metric cache + our scorer) against what upstream NAVSIM
returned on them (tests/data/navsim-mini/README.md): v2 one-stage EPDMS with EC left out."""
from __future__ import annotations

import numpy as np
import pytest

from pipelines.pdm.cache import MetricCacheConfig, build_context
from pipelines.pdm.config import get_config
from pipelines.pdm.scorer import score_trajectories
from pipelines.scenes.filters import SceneFilter, scene_windows
from pipelines.scenes.logs import read_log
from pipelines.scenes.maps import load_map

LOG = "2021.09.07.00.00.00_veh-99_00001_00020"
#: token -> (human, constant velocity, accelerating at 2 m/s^2) scores NAVSIM returned
NAVSIM_V2 = {"3117be3416acbba3": (0.9535, 0.9535, 1.0), "a6cf070c240e020b": (0.9089, 0.9573, 0.0)}


@pytest.fixture(scope="module")
def windows(fixture_root):
    log = read_log(fixture_root / "navsim_logs" / "mini" / f"{LOG}.pkl")
    nmap = load_map(fixture_root / "maps", log.map_location)
    return {w.token: (w, nmap, log) for w in scene_windows(log, SceneFilter(frame_interval=1))}


@pytest.mark.parametrize("token", sorted(NAVSIM_V2))
def test_v2_scores_match_navsim(windows, token):
    w, nmap, log = windows[token]
    ctx = build_context(w, nmap, MetricCacheConfig("v2"))
    v = float(np.hypot(*log.ego_velocity[w.current_index]))
    t = np.arange(1, 9) * 0.5
    zeros = np.zeros(8)
    cands = np.stack([
        w.future_trajectory(8),
        np.stack([(np.arange(8, dtype=np.float32) + 1) * np.float32(0.5) * np.float32(v), zeros, zeros], -1),
        np.stack([v * t + 0.5 * 2.0 * t**2, zeros, zeros], -1),
    ])
    sub = score_trajectories(ctx, cands, 0.5, get_config("v2"))
    np.testing.assert_allclose(sub.score, NAVSIM_V2[token], atol=5e-5)
    if token == "a6cf070c240e020b":  # accelerating through the red light of connector 4001
        assert sub.traffic_light_compliance.tolist() == [1.0, 1.0, 0.0]
