"""Sharded commands as real processes: SIGINT / SIGTERM (to the process or its group) exit 130 within seconds
with the pool shut down and no child left, finished shards are kept and a rerun resumes; `kill -9` of a run
leaves no worker, forkserver or resource tracker behind."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from proc_tree import descendants

from pipelines.core.executors import ExecutorConfig

from pipelines.synth.stage import SynthConfig, generate_world

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")

#: A run must be gone this long after its signal (a couple of seconds on a quiet machine; tests share a busy one).
EXIT_WITHIN_S = 10.0


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """10 logs x 24 frames (11 scenes each; 8 logs in synth_train), no LiDAR, and a 4-entry vocabulary."""
    root = tmp_path_factory.mktemp("sigworld")
    generate_world(SynthConfig(logs=10, frames_per_log=24, maps=1, lidar=False, cameras="none", nav_splits=False,
                               seed=2, test_fraction=0.2),
                   root / "w", ExecutorConfig(kind="serial"))
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=-1) for v in (0.0, 3.0, 6.0, 9.0)])
    np.save(root / "vocab.npy", vocab.astype(np.float32))
    return root


def _cddrive() -> list[str]:
    script = Path(sys.executable).with_name("cddrive")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "cddrive_cli.app"]


def _start(args: list[str], tmp: Path) -> subprocess.Popen:
    """Start a command in its own process group, SIGINT not ignored, output to a file (a pipe would keep the test
    waiting on processes that outlive the command)."""
    env = dict(os.environ, CDDRIVE_CACHE_ROOT=str(tmp / "cache_root"))
    log = tmp / f"output-{time.monotonic_ns()}.txt"
    with open(log, "w") as fh:
        proc = subprocess.Popen(_cddrive() + args, stdout=fh, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    proc.log_path = log
    return proc


def _output(proc: subprocess.Popen) -> str:
    return proc.log_path.read_text()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie has exited


def _wait_for(predicate, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            pytest.fail(f"the command ended (rc {proc.returncode}) before the test could signal it:\n"
                        f"{_output(proc)}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("timed out waiting for the command to make progress")
        time.sleep(0.05)


def _signal_and_wait(proc: subprocess.Popen, sig: int, group: bool) -> tuple[int, float, str, set[int]]:
    """Send `sig` (to the group or the process); returns (rc, seconds to exit, output, children still alive)."""
    children = descendants(proc.pid)
    assert children, "the pool's processes should be running"
    t0 = time.monotonic()
    (os.killpg if group else os.kill)(proc.pid, sig)
    try:
        rc = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the command did not exit after the signal")
    took = time.monotonic() - t0
    deadline = time.monotonic() + 5.0
    while any(_alive(c) for c in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = {c for c in children if _alive(c)}
    for c in left:  # do not leave them to the other tests
        os.kill(c, signal.SIGKILL)
    return rc, took, _output(proc), left


def _shards(cache: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in (cache / "shards").glob("*.scenes.arrow")}


def test_sigint_and_group_sigterm_keep_shards_and_a_rerun_resumes(world, tmp_path):
    cache = tmp_path / "cache"
    common = ["--data-root", str(world / "w"), "--split", "synth_train", "--cache-dir", str(cache), "--workers", "2"]
    cache_metrics = ["cache-metrics", "--vocab", str(world / "vocab.npy"), "--out", str(tmp_path / "targets")] + common
    # 1. SIGINT to the process (kill -INT, a scheduler's stop)
    proc = _start(cache_metrics, tmp_path)
    _wait_for(lambda: len(_shards(cache)) >= 1, 120, proc)
    rc, took, output, alive = _signal_and_wait(proc, signal.SIGINT, group=False)
    assert rc == 130, output
    assert "interrupted (SIGINT)" in output and "rerun" in output
    assert took < EXIT_WITHIN_S, f"exit took {took:.1f} s"
    assert not alive, f"processes left behind: {alive}"
    kept = _shards(cache)
    assert 1 <= len(kept) < 8  # finished shards kept, the run was cut short
    assert not list((cache / "shards").glob(".*.tmp"))  # stopped workers removed their temporary files
    # 2. SIGTERM to the process group, in another sharded command on the same cache (it resumes the cache)
    proc = _start(["score", "--trajectories", str(world / "vocab.npy"), "--out", str(tmp_path / "s.parquet")] + common,
                  tmp_path)
    _wait_for(lambda: len(_shards(cache)) > len(kept), 120, proc)
    rc, took, output, alive = _signal_and_wait(proc, signal.SIGTERM, group=True)
    assert rc == 130 and "interrupted (SIGTERM)" in output, output
    assert took < EXIT_WITHIN_S and not alive
    assert not (tmp_path / "s.parquet").exists()
    before = _shards(cache)
    assert all(before[name] == mtime for name, mtime in kept.items())  # reused, not rebuilt
    # 3. the rerun finishes the rest and reuses every finished shard
    rerun = subprocess.run(_cddrive() + cache_metrics, capture_output=True, text=True, timeout=600,
                           env=dict(os.environ, CDDRIVE_CACHE_ROOT=str(tmp_path / "cache_root")))
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert f"{len(before)} logs reused" in rerun.stdout
    after = _shards(cache)
    assert len(after) == 8 and all(after[name] == mtime for name, mtime in before.items())


def test_kill_9_leaves_no_process_behind(world, tmp_path):
    cache = tmp_path / "cache"
    proc = _start(["cache-metrics", "--data-root", str(world / "w"), "--split", "synth_train", "--vocab",
                   str(world / "vocab.npy"), "--out", str(tmp_path / "t"), "--cache-dir", str(cache),
                   "--workers", "2"], tmp_path)
    _wait_for(lambda: len(_shards(cache)) >= 1, 120, proc)
    children = descendants(proc.pid)
    assert len(children) >= 3  # two workers, the forkserver (and the resource tracker)
    rc, _, _, alive = _signal_and_wait(proc, signal.SIGKILL, group=False)
    assert rc == -signal.SIGKILL
    assert not alive, f"processes that outlived their parent: {alive}"


@pytest.mark.slow
def test_synth_sigterm_then_rerun_resumes(tmp_path):
    root = tmp_path / "w"
    args = ["synth", "--out", str(root), "--logs", "10", "--frames-per-log", "20", "--maps", "1", "--no-lidar",
            "--workers", "2", "--seed", "1"]
    logs = root / "navsim_logs" / "synth"
    rows = lambda: [p for p in (root / ".synth_progress").glob("*.json") if p.stem.startswith("20")]  # noqa: E731
    proc = _start(args, tmp_path)
    _wait_for(lambda: len(rows()) >= 1, 120, proc)  # one log finished and recorded
    rc, took, output, alive = _signal_and_wait(proc, signal.SIGTERM, group=False)
    assert rc == 130 and "interrupted (SIGTERM)" in output, output
    assert took < EXIT_WITHIN_S and not alive
    recorded = rows()
    assert 1 <= len(recorded) <= len(list(logs.glob("*.pkl"))) < 10 and not (root / "manifest.json").exists()
    rerun = subprocess.run(_cddrive() + args, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert (root / "manifest.json").is_file() and len(list(logs.glob("*.pkl"))) == 10
    assert re.search(rf"resumed logs\s*\S\s*{len(recorded)}\b", rerun.stdout), rerun.stdout
    assert not (root / ".synth_progress").exists()
