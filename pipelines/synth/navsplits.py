"""NAVSIM-style challenging splits of the synthetic world: synth_navtrain and synth_navtest.

NAVSIM's navtrain / navtest (NAVSIM paper, arXiv 2406.15349, data curation; docs/splits.md: "filtered for
challenging scenarios", overlapping scenes, frame_interval 1) keep, out of every 4 + 10 frame window of the
trainval / test logs, the scenes where
  - extrapolating the ego history fails: a constant-velocity agent (NAVSIM's ConstantVelocityAgent, the
    current speed held along the current heading for 8 poses at 0.5 s) scores PDMS < 0.8, and
  - the logged human drives well: the human trajectory scores PDMS >= 0.8 (drops annotation errors and
    scenes NAVSIM's own simulation cannot follow),
both with the v1 PDM score (NAVSIM v1.1). The same rule is applied here with our own metric cache and
scorer (pipelines.pdm, v1), over the windows of synth_train (-> synth_navtrain) and synth_test
(-> synth_navtest). The split YAMLs list the kept current-frame tokens (as NAVSIM's do) and
`<splits>/nav_scene_scores.parquet` holds every window's two scores and whether it was kept.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.core.atomic import atomic_path
from pipelines.core.errors import CddriveError
from pipelines.core.geometry import constant_velocity_poses
from pipelines.scenes.filters import SceneFilter, scene_windows

#: NAVSIM's thresholds (v1 PDMS): constant velocity must fail, the human must pass
CV_PDMS_BELOW = 0.8
HUMAN_PDMS_AT_LEAST = 0.8
SCORES_NAME = "nav_scene_scores.parquet"
#: the windows scored: those of the synth_* splits (and of navtrain / navtest)
WINDOWS = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True)


def keep_window(cv_pdms: float, human_pdms: float) -> bool:
    """NAVSIM's selection rule for one window: constant velocity fails (PDMS < 0.8) and the logged trajectory
    passes (PDMS >= 0.8); a window with a NaN score (not scored) is not kept."""
    return bool(cv_pdms < CV_PDMS_BELOW and human_pdms >= HUMAN_PDMS_AT_LEAST)


@dataclass(frozen=True)
class NavFilterTask:
    log_path: str
    maps_root: str


def score_log(task: NavFilterTask) -> list[dict[str, Any]]:
    """Worker: v1 PDMS of the constant-velocity agent and of the logged (expert) trajectory in every window
    of one log. Returns rows (token, log_name, cv_pdms, human_pdms, kept); a window whose metric cache cannot
    be built (no route on the map) is not kept and has NaN scores."""
    from pipelines.pdm.cache import MetricCacheConfig, build_context
    from pipelines.pdm.config import get_config
    from pipelines.pdm.scorer import score_trajectories
    from pipelines.scenes.logs import read_log
    from pipelines.scenes.maps import load_map

    log = read_log(task.log_path)
    nmap = load_map(task.maps_root, log.map_location)
    cfg, mc = get_config("v1"), MetricCacheConfig(version="v1")
    rows = []
    for w in scene_windows(log, WINDOWS):
        try:
            ctx = build_context(w, nmap, mc)
        except CddriveError:
            rows.append({"token": w.token, "log_name": log.name, "cv_pdms": float("nan"),
                         "human_pdms": float("nan"), "kept": False})
            continue
        poses = np.stack([constant_velocity_poses(np.asarray(w.current_frame.ego_dynamic_state)[None, :2])[0],
                          w.future_trajectory(8)])
        score = score_trajectories(ctx, poses, 0.5, cfg).score
        cv, human = float(score[0]), float(score[1])
        rows.append({"token": w.token, "log_name": log.name, "cv_pdms": cv, "human_pdms": human,
                     "kept": keep_window(cv, human)})
    return rows


def write_scores(path: str | Path, rows: list[dict[str, Any]]) -> Path:
    """Every scored window: token, log_name, cv_pdms, human_pdms (float64, NaN when unscored), kept."""
    table = pa.table({"token": pa.array([r["token"] for r in rows], pa.string()),
                      "log_name": pa.array([r["log_name"] for r in rows], pa.string()),
                      "cv_pdms": pa.array([r["cv_pdms"] for r in rows], pa.float64()),
                      "human_pdms": pa.array([r["human_pdms"] for r in rows], pa.float64()),
                      "kept": pa.array([r["kept"] for r in rows], pa.bool_())})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def nav_filter(logs: list[str], rows: list[dict[str, Any]]) -> SceneFilter:
    """The scene filter of a challenging split: the kept windows of `logs` (tokens in log and frame order)."""
    wanted = set(logs)
    tokens = tuple(r["token"] for r in rows if r["kept"] and r["log_name"] in wanted)
    return WINDOWS.replace(log_names=tuple(sorted(wanted)), tokens=tokens)
