"""End-to-end parity with NAVSIM: metric cache + scores of synthetic-world scenes, ours vs upstream.

Needs upstream `navsim` (and nuplan-devkit, hydra) importable; skipped otherwise. Run with
`-m navsim`, e.g. in an environment where NAVSIM is installed:

    python -m pytest -m navsim tests/pdm/test_parity_navsim_scores.py

The installed NAVSIM decides the version compared: main (v2, EPDMS, one-stage, log replay, human
filter on) or tag v1.1 (PDMS). For every scene of a small synthetic world, a set of candidates (the
human, constant velocity, braking, accelerating, swerving, turning) is scored the way NAVSIM evaluates
(one `pdm_score` call per candidate, PDM-Closed as proposal 0) and by cddrive's `score_trajectories`;
discrete sub-scores must be identical, EP and the score within 1e-3.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

pytestmark = pytest.mark.navsim

DISCRETE = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
            "traffic_light_compliance", "time_to_collision_within_bound", "lane_keeping", "history_comfort",
            "comfort")
MAX_SCENES = int(os.environ.get("CDDRIVE_PARITY_SCENES", "24"))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    pytest.importorskip("hydra")
    from pipelines.core.executors import ExecutorConfig
    from pipelines.synth.stage import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("world")
    logs = int(os.environ.get("CDDRIVE_PARITY_LOGS", "4"))
    generate_world(SynthConfig(logs=logs, frames_per_log=20, maps=2, seed=7, lidar=False), root,
                   ExecutorConfig(kind="serial"))
    return root


def _candidates(human: np.ndarray, speed: float) -> np.ndarray:
    """(K, 8, 3) local candidates around the human trajectory."""
    t = np.arange(1, 9) * 0.5
    out = [human]
    for a in (0.0, -3.0, 2.0):  # constant velocity, braking, accelerating straight ahead
        x = np.maximum(speed * t + 0.5 * a * t**2, 0.0) if a < 0 else speed * t + 0.5 * a * t**2
        if a < 0:
            x = np.maximum.accumulate(x)
        out.append(np.stack([x, np.zeros(8), np.zeros(8)], axis=-1))
    for dy in (-3.5, -1.0, 1.0, 3.5):  # lateral offsets: lane changes, swerves, off-road
        shifted = human.copy()
        shifted[:, 1] += dy * np.clip(t / 2.0, 0, 1)
        out.append(shifted)
    for curv in (-0.08, 0.08):  # turning arcs
        s = np.maximum(speed, 3.0) * t
        h = curv * s
        out.append(np.stack([np.sin(h) / curv, (1 - np.cos(h)) / curv, h], axis=-1))
    out.append(np.zeros((8, 3)))  # standing still
    return np.stack(out).astype(np.float64)


def test_scores_match_navsim(world):
    from pipelines.pdm.cache import MetricCacheConfig, build_context
    from pipelines.pdm.config import get_config
    from pipelines.pdm.navsim_reference import NavsimReference
    from pipelines.pdm.scorer import score_trajectories
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import list_logs, load_frame_dicts, read_log
    from pipelines.scenes.maps import load_map

    navsim = NavsimReference(world / "maps")
    version = navsim.version
    ours_cfg = get_config(version)
    mismatches: list[str] = []
    n_scored = 0
    for path in list_logs(world / "navsim_logs" / "synth"):
        log = read_log(path)
        dicts = load_frame_dicts(path)
        nmap = load_map(world / "maps", log.map_location)
        for w in scene_windows(log, SceneFilter(frame_interval=3)):
            if n_scored >= MAX_SCENES:
                break
            mc = navsim.metric_cache(dicts[w.start:w.start + w.num_frames])
            ctx = build_context(w, nmap, MetricCacheConfig(version))
            cands = _candidates(w.future_trajectory(8), float(np.hypot(*log.ego_velocity[w.current_index])))
            ours = score_trajectories(ctx, cands, 0.5, ours_cfg)
            for k, poses in enumerate(cands):
                ref = navsim.score(mc, poses)
                for name in DISCRETE:
                    mine = getattr(ours, name, None)
                    if name in ref and mine is not None and float(ref[name]) != float(mine[k]):
                        mismatches.append(f"{w.token} cand {k} {name}: navsim {ref[name]} ours {mine[k]}")
                for name in ("ego_progress", "score"):
                    if abs(float(ref[name]) - float(getattr(ours, name)[k])) > 1e-3:
                        mismatches.append(f"{w.token} cand {k} {name}: navsim {float(ref[name]):.5f} "
                                          f"ours {float(getattr(ours, name)[k]):.5f}")
            n_scored += 1
    assert n_scored > 0
    assert not mismatches, f"{len(mismatches)} mismatches over {n_scored} scenes:\n" + "\n".join(mismatches[:40])
