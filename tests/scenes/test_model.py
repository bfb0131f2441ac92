"""`Log.ego_pose` and `SceneWindow`'s trajectories are NAVSIM's to the bit: NAVSIM takes each frame's heading
from its own quaternion (`Scene._build_ego_status`: pyquaternion's yaw) and converts one (n, 3) block of
global poses per call (`get_future_trajectory(n)`, `get_history_trajectory()`); the vectorised code must give
those numbers exactly, for level and tilted quaternions and for norms a little off 1. (The per-frame and
per-block functions are checked against the upstream formulas in tests/core/test_geometry.py.)"""
import dataclasses

import numpy as np
import pytest

from pipelines.core.geometry import absolute_to_relative_se2, yaw_from_quaternion
from pipelines.scenes.filters import SceneFilter, scene_windows
from pipelines.scenes.logs import read_log
from pipelines.scenes.model import Log, SceneWindow

LOG = "2021.09.07.00.00.00_veh-99_00001_00020"


@pytest.fixture()
def fixture_log(fixture_root):
    return read_log(fixture_root / "navsim_logs" / "mini" / f"{LOG}.pkl")


def _tilted(log: Log, seed: int) -> Log:
    """The log with quaternions of roll and pitch up to ~0.05 rad, some with |q|^2 off 1 by 1e-15 or 1e-10."""
    rng = np.random.default_rng(seed)
    frames = []
    for i, fr in enumerate(log.frames):
        q = np.asarray(fr.ego_rotation) + np.concatenate([[0.0], rng.normal(0, 0.02, 2), [rng.normal(0, 0.3)]])
        q = q / np.linalg.norm(q) * (1.0, 1.0 + 1e-15, 1.0 + 1e-10)[i % 3]
        xy = np.asarray(fr.ego_translation) + np.array([rng.normal(0, 30), rng.normal(0, 30), 0.0])
        frames.append(dataclasses.replace(fr, ego_rotation=q, ego_translation=xy))
    return Log(log.name, tuple(frames))


def _navsim_way(window: SceneWindow, n: int) -> tuple[np.ndarray, np.ndarray]:
    """NAVSIM's steps one call at a time: a (3,) pose per frame, one block per trajectory."""
    poses = [np.array([f.ego_translation[0], f.ego_translation[1], yaw_from_quaternion(f.ego_rotation)])
             for f in window.frames]
    c = window.num_history_frames - 1
    future = absolute_to_relative_se2(np.array(poses[c + 1:c + n + 1]), poses[c])
    history = absolute_to_relative_se2(np.array(poses[:c + 1]), poses[c])
    return future, history


@pytest.mark.parametrize("seed", [None, 0, 1])
def test_trajectories_are_navsims_call_by_call(fixture_log, seed):
    log = fixture_log if seed is None else _tilted(fixture_log, seed)
    yaws = [yaw_from_quaternion(f.ego_rotation) for f in log.frames]
    assert np.array_equal(log.ego_pose[:, 2], yaws)
    assert np.array_equal([f.ego_pose for f in log.frames], log.ego_pose)
    for w in scene_windows(log, SceneFilter(frame_interval=1)):
        for n in (1, 8, 10):
            future, history = _navsim_way(w, n)
            assert np.array_equal(w.future_trajectory(n), future), (w.token, n)
        assert np.array_equal(w.history_trajectory(), history), w.token


def test_fixture_trajectory_is_what_navsim_returned(fixture_log):
    """The fixture README gives NAVSIM's numbers rounded: (5, 0, 0) ... (40, 0, 0), history -15 ... 0."""
    w = scene_windows(fixture_log, SceneFilter())[0]
    fut, hist = w.future_trajectory(8), w.history_trajectory()
    assert np.allclose(fut, np.stack([np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)], 1), rtol=0, atol=1e-9)
    assert np.allclose(hist, np.stack([[-15.0, -10.0, -5.0, 0.0], np.zeros(4), np.zeros(4)], 1), rtol=0, atol=1e-9)
    assert np.array_equal(hist[-1], np.zeros(3))
