"""End-to-end parity with NAVSIM: metric cache + scores of synthetic-world scenes, ours vs upstream, whole logs.

Needs upstream `navsim` (and nuplan-devkit, hydra) importable; skipped otherwise. Run with `-m navsim`, e.g. in
an environment where NAVSIM is installed:

    python -m pytest -m navsim tests/pdm/test_parity_navsim_scores.py

The installed NAVSIM decides the version compared: main (v2, EPDMS, one-stage, log replay, human filter on) or
tag v1.1 (PDMS). Every scene of every log of a synthetic world (seed CDDRIVE_PARITY_SEED, every window of the
log: frame interval 1; in the first log a car cuts in at frame 6 -- it overlaps the ego, then stays parked 30 m
ahead -- since the synthetic traffic never overlaps the ego by itself) is cached the way NAVSIM's caching runs:
one MetricCacheProcessor per log visiting the log's scenes in order, so PDM-Closed's collided set carries from
scene to scene; and by cddrive's `build_log_contexts` (pdm_closed_memory "navsim"). A set of candidates (the
human, constant velocity, braking, accelerating, swerving, turning, standing still) is scored the way NAVSIM
evaluates (one `pdm_score` call per candidate, PDM-Closed as proposal 0) and by cddrive's `evaluate` (the
candidates and the HumanAgent row).

Bar: discrete sub-scores identical; EP, raw progress and the score within 1e-9. A row cddrive flags `unstable`
is a coin flip for the flagged sub-scores (and the score): differences there are counted and reported, not
failed; every other difference fails. CDDRIVE_PARITY_REPORT=path.json writes the counts.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytestmark = pytest.mark.navsim

DISCRETE = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
            "traffic_light_compliance", "time_to_collision_within_bound", "lane_keeping", "history_comfort",
            "comfort")
CONTINUOUS = ("ego_progress", "progress_m", "score")
TOL = 1e-9
SEED = int(os.environ.get("CDDRIVE_PARITY_SEED", "23"))
LOGS = int(os.environ.get("CDDRIVE_PARITY_LOGS", "3"))
FRAMES = int(os.environ.get("CDDRIVE_PARITY_FRAMES", "20"))


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    pytest.importorskip("navsim")
    pytest.importorskip("nuplan")
    pytest.importorskip("hydra")
    from pipelines.core.executors import ExecutorConfig
    from pipelines.synth.stage import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("world")
    generate_world(SynthConfig(logs=LOGS, frames_per_log=FRAMES, maps=2, seed=SEED, lidar=False, cameras="none",
                               nav_splits=False), root,
                   ExecutorConfig(kind="serial"))
    return root


def _candidates(human: np.ndarray, speed: float) -> np.ndarray:
    """(K, 8, 3) local candidates around the human trajectory."""
    t = np.arange(1, 9) * 0.5
    out = [human]
    for a in (0.0, -3.0, 2.0):  # constant velocity, braking, accelerating straight ahead
        x = speed * t + 0.5 * a * t**2
        if a < 0:
            x = np.maximum.accumulate(np.maximum(x, 0.0))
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


def _compare(tag: str, ref: dict, mine: dict, flags: int, tally: dict) -> None:
    """Count one row; a difference in a sub-score whose bit is set (or in EP / the score of a flagged row) is a
    coin flip, any other difference a mismatch."""
    from pipelines.pdm.unstable import UNSTABLE_BITS
    tally["rows"] += 1
    tally["unstable_rows"] += bool(flags)
    differs = False
    for name in DISCRETE + CONTINUOUS:
        if name not in ref or mine.get(name) is None:
            continue
        a, b = float(ref[name]), float(mine[name])
        tol = TOL if name in CONTINUOUS else 0.0
        if abs(a - b) <= tol:
            continue
        excused = bool(flags & UNSTABLE_BITS.get(name, 0)) or (name in ("ego_progress", "score") and bool(flags))
        if excused:
            differs = True
            continue
        tally["mismatches"].append(f"{tag} {name}: navsim {a!r} ours {b!r} (unstable {flags})")
    tally["unstable_rows_differing"] += differs


def test_scores_match_navsim_over_whole_logs(world):
    from pipelines.pdm.cache import MetricCacheConfig, build_log_contexts
    from pipelines.pdm.config import get_config
    from pipelines.pdm.navsim_reference import NavsimReference
    from pipelines.pdm.scorer import evaluate
    from pipelines.scenes.filters import SceneFilter, scene_windows
    from pipelines.scenes.logs import frame_to_dict, list_logs, read_log
    from pipelines.scenes.maps import load_map
    from scenes import with_cut_in

    navsim = NavsimReference(world / "maps")
    version = navsim.version
    cfg = get_config(version)
    tally = {"rows": 0, "unstable_rows": 0, "unstable_rows_differing": 0, "scenes": 0, "mismatches": [],
             "collided_sets_differing": 0, "pdm_closed_remembering": 0}
    for i, path in enumerate(list_logs(world / "navsim_logs" / "synth")):
        log = read_log(path)
        if i == 0:
            log = with_cut_in(log, 6, 30.0)
        dicts = [frame_to_dict(f) for f in log.frames]
        nmap = load_map(world / "maps", log.map_location)
        windows = scene_windows(log, SceneFilter(frame_interval=1))
        theirs = navsim.log_metric_caches([dicts[w.start:w.start + w.num_frames] for w in windows])
        ours = list(build_log_contexts(windows, nmap, MetricCacheConfig(version)))
        for (w, ctx), (mc, collided) in zip(ours, theirs):
            assert not isinstance(ctx, Exception), ctx
            tally["scenes"] += 1
            tally["collided_sets_differing"] += set(ctx.pdm_closed_collided) != set(collided)
            tally["pdm_closed_remembering"] += bool(ctx.pdm_closed_collided)
            cands = _candidates(w.future_trajectory(8), float(np.hypot(*log.ego_velocity[w.current_index])))
            ev = evaluate(ctx, cands, 0.5, cfg, human_agent=True)
            for k, poses in enumerate(cands):
                ref = navsim.score(mc, poses)
                mine = {n: float(v[k]) for n, v in ev.candidates.as_dict().items() if n != "unstable"}
                _compare(f"{w.token} cand {k}", ref, mine, int(ev.candidates.unstable[k]), tally)
                if k == 0 and ev.human_agent is not None:  # the HumanAgent drives the logged future: candidate 0
                    agent = {n: float(v[0]) for n, v in ev.human_agent.as_dict().items() if n != "unstable"}
                    _compare(f"{w.token} HumanAgent", ref, agent, int(ev.human_agent.unstable[0]), tally)
    report = {"navsim": version, "seed": SEED, "logs": LOGS, "frames_per_log": FRAMES,
              **{k: (len(v) if k == "mismatches" else v) for k, v in tally.items()}}
    print("parity:", json.dumps(report))
    if os.environ.get("CDDRIVE_PARITY_REPORT"):
        with open(os.environ["CDDRIVE_PARITY_REPORT"], "w", encoding="utf-8") as fh:
            json.dump({**report, "mismatch_lines": tally["mismatches"][:200]}, fh, indent=1)
    assert tally["scenes"] > 0 and tally["pdm_closed_remembering"] > 0
    assert tally["collided_sets_differing"] == 0, report
    assert not tally["mismatches"], f"{report}:\n" + "\n".join(tally["mismatches"][:40])
