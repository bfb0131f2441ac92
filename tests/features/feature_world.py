"""Helpers of the feature tests: a small feature-caching world (the navsim-mini fixture log and maps, plus
PCD files and, for the camera tests, JPEGs written here) and a 4-entry vocabulary."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from pipelines.core.executors import ExecutorConfig
from pipelines.scenes.filters import SceneFilter, Split
from pipelines.scenes.logs import read_log
from pipelines.scenes.pcd import write_pcd

SERIAL = ExecutorConfig(kind="serial")
TOKENS = ("3117be3416acbba3", "ec1119b75b6c2527", "a6cf070c240e020b")


def vocabulary() -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    return np.stack([np.stack([v * t, w * t, np.zeros(8)], axis=-1)
                     for v, w in ((0.0, 0.0), (5.0, 0.0), (10.0, 0.0), (8.0, 1.0))])


def cloud(i: int) -> np.ndarray:
    """(6, N) points: 3 + i points in the x bin of 10 m, one per frame at (i, -i), ground points below 0.2 m."""
    pts = [[10.1, 0.1, 1.0]] * (3 + i % 4) + [[float(i), float(-i), 1.5]] + [[3.0, 3.0, 0.1]] * 10
    xyz = np.asarray(pts, dtype=np.float32).T
    return np.concatenate([xyz, np.zeros((3, xyz.shape[1]), np.float32)])


def make_world(root: Path, fixture_root: Path) -> Split:
    logs = root / "navsim_logs" / "mini"
    logs.mkdir(parents=True)
    for p in (fixture_root / "navsim_logs" / "mini").glob("*.pkl"):
        shutil.copy(p, logs / p.name)
        log = read_log(logs / p.name)
        for i, fr in enumerate(log.frames):
            write_pcd(root / "sensor_blobs" / "mini" / fr.lidar_path, cloud(i))
    return Split("mini", "mini", logs, SceneFilter(frame_interval=1, tokens=TOKENS), "test")
