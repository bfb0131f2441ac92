"""`--executor ray` as users run it, on a real local Ray (issue 30): `cddrive cache-metrics` with no address (a
local cluster started for the run) and with `--ray-address auto` (a cluster `ray start --head` left running) writes
the same bytes as the process pool; a worker killed in a task is retried (same bytes, the retry counted); workers
killed until the retries run out exit 4 with the worker loss as the headline, never 2 ("bad input"); a wrong
address exits 2 within seconds naming it, a signal during the connection exits 130 at once; SIGINT during a run
exits 130 and leaves no task running on the cluster.

Marked `ray` (about three minutes on a busy 2-core machine, so not in the default run): `pytest -m ray`. CI runs them
as a step of their own (`.ci/run`); there a missing Ray fails the module instead of skipping it.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from proc_tree import descendants

from pipelines.core.executors import ExecutorConfig

from pipelines.synth.stage import SynthConfig, generate_world

if os.environ.get("CI"):
    import ray  # noqa: F401  (CI installs the dev extra, Ray included: a missing Ray is a failure, not a skip)
else:
    pytest.importorskip("ray")

pytestmark = [pytest.mark.ray,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]

REPO = Path(__file__).resolve().parents[2]
#: the documented bound for a wrong address (issue 30: 20 s, CLI start-up included) and for a signal's exit
BAD_ADDRESS_WITHIN_S = 20.0
SIGNAL_EXIT_WITHIN_S = 5.0


def _bin(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def _env(tmp: Path, ray_tmpdir: Path) -> dict[str, str]:
    """The environment of a command: this checkout first on the path (the cluster's workers import it too), its
    own metric-cache root, Ray's temporary directory (where `ray start` records its cluster), no RAY_ADDRESS."""
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in [env.get("PYTHONPATH")] if p])
    env["CDDRIVE_CACHE_ROOT"] = str(tmp / "cache_root")
    env["RAY_TMPDIR"] = str(ray_tmpdir)
    return env


def _short_tmpdir(prefix: str) -> Path:
    """Ray's unix sockets live under RAY_TMPDIR: keep the path short (pytest's own are too long)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))


def _busy_workers(roots: set[int]) -> list[int]:
    """Ray workers running one of our tasks (process title `ray::_apply`) among the descendants of `roots`."""
    busy = []
    for pid in descendants(*roots):
        try:
            if Path(f"/proc/{pid}/cmdline").read_bytes().startswith(b"ray::_apply"):
                busy.append(pid)
        except OSError:
            continue
    return busy


class Cluster:
    """A local cluster as users start it: `ray start --head --block` in a session of its own (so that the test
    stops exactly its processes, never anyone else's Ray), its address recorded under its RAY_TMPDIR."""

    def __init__(self, base: Path):
        self.tmpdir = _short_tmpdir("cdray")
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        env = _env(base, self.tmpdir)
        self.log = base / "ray_start.log"
        self.proc = subprocess.Popen([_bin("ray"), "start", "--head", "--block", f"--port={self.port}",
                                      "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
                                     stdout=open(self.log, "w"), stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True, cwd=base)
        address_file = self.tmpdir / "ray" / "ray_current_cluster"
        deadline = time.monotonic() + 180
        while not (address_file.is_file() and address_file.read_text().strip()):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"`ray start --head` did not come up:\n{self.log.read_text()}")
            time.sleep(0.2)
        self.address = address_file.read_text().strip()

    def busy(self) -> list[int]:
        return _busy_workers({self.proc.pid} | self._group())

    def _group(self) -> set[int]:
        """The live processes of the cluster's session (zombies have exited)."""
        out = set()
        for entry in Path("/proc").iterdir():
            if entry.name.isdigit():
                try:
                    fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                except (OSError, IndexError):
                    continue
                if fields[0] != "Z" and int(fields[2]) == self.proc.pid:
                    out.add(int(entry.name))
        return out

    def stop(self) -> None:
        for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + wait
            while self._group() and time.monotonic() < deadline:
                time.sleep(0.2)
        self.proc.wait(timeout=10)
        shutil.rmtree(self.tmpdir, ignore_errors=True)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """5 logs x 24 frames (4 in synth_train, 11 scenes each), a 4-entry vocabulary, and the process pool's output
    of cache-metrics on them (the reference)."""
    root = tmp_path_factory.mktemp("rayworld")
    generate_world(SynthConfig(logs=5, frames_per_log=24, maps=1, lidar=False, cameras="none", nav_splits=False,
                               seed=2, test_fraction=0.2), root / "w", ExecutorConfig(kind="serial"))
    t = np.arange(1, 9) * 0.5
    vocab = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=-1) for v in (0.0, 3.0, 6.0, 9.0)])
    np.save(root / "vocab.npy", vocab.astype(np.float32))
    empty = _short_tmpdir("cdnone")
    ref = _run(root, "process", empty, [])
    shutil.rmtree(empty, ignore_errors=True)
    assert ref.returncode == 0, ref.output
    return root


@pytest.fixture(scope="module")
def cluster(world):
    c = Cluster(world)
    yield c
    c.stop()


def _args(root: Path, name: str, extra: list[str]) -> list[str]:
    return [_bin("cddrive"), "cache-metrics", "--data-root", "w", "--split", "synth_train", "--vocab", "vocab.npy",
            "--out", f"t_{name}", "--cache-dir", f"c_{name}", "--workers", "2"] + extra


class Run:
    def __init__(self, proc: subprocess.Popen, log: Path, seconds: float):
        self.returncode, self.output, self.seconds = proc.returncode, log.read_text(), seconds


def _start(root: Path, name: str, ray_tmpdir: Path, extra: list[str]) -> tuple[subprocess.Popen, Path]:
    """Start the command in `root` (relative paths: the cluster's workers must see them as the command does), in a
    session of its own with SIGINT at its default, output to a file."""
    log = root / f"{name}-{time.monotonic_ns()}.log"
    proc = subprocess.Popen(_args(root, name, extra), stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=root,
                            env=_env(root, ray_tmpdir), start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    proc.t0 = time.monotonic()
    return proc, log


def _wait(proc: subprocess.Popen, log: Path, timeout: float = 600) -> Run:
    proc.wait(timeout=timeout)
    return Run(proc, log, time.monotonic() - proc.t0)


def _run(root: Path, name: str, ray_tmpdir: Path, extra: list[str]) -> Run:
    executor = [] if name == "process" else ["--executor", "ray"]
    return _wait(*_start(root, name, ray_tmpdir, executor + extra))


def _manifest(path: Path) -> dict:
    data = json.loads(path.read_text())
    data.pop("created")
    data.pop("ray_cluster", None)
    data["inputs"].pop("cache_dir", None)
    return data


def _assert_same_outputs(root: Path, name: str) -> None:
    """`t_<name>` and `c_<name>` hold the process run's files byte for byte (manifests: but for their time, the
    cache's path and the Ray cluster they record)."""
    for kind in ("t", "c"):
        ref, got = root / f"{kind}_process", root / f"{kind}_{name}"
        files = sorted(p.relative_to(ref) for p in ref.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(got) for p in got.rglob("*") if p.is_file())
        assert len(files) >= 10
        for rel in files:
            if rel.name == "manifest.json":
                assert _manifest(ref / rel) == _manifest(got / rel), rel
            else:
                assert (ref / rel).read_bytes() == (got / rel).read_bytes(), rel


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_local_and_running_cluster_write_the_process_pools_bytes(world, cluster):
    # no address, no RAY_ADDRESS, nothing left running by `ray start` (under this RAY_TMPDIR): a local cluster
    empty = _short_tmpdir("cdnone")
    try:
        local = _run(world, "local", empty, [])
    finally:
        shutil.rmtree(empty, ignore_errors=True)
    assert local.returncode == 0, local.output
    assert "started a local Ray cluster at" in _flat(local.output)
    _assert_same_outputs(world, "local")
    recorded = json.loads((world / "t_local" / "manifest.json").read_text())["ray_cluster"]
    assert recorded["how"] == "started" and recorded["cpus"] >= 1 and recorded["max_retries"] == 3
    # --ray-address auto: the cluster `ray start --head` left running (recorded under its RAY_TMPDIR)
    joined = _run(world, "auto", cluster.tmpdir, ["--ray-address", "auto"])
    assert joined.returncode == 0, joined.output
    assert f"joined the Ray cluster at {cluster.address}" in _flat(joined.output)
    assert "Ray: 4 tasks done, 0 retried after a lost worker (--ray-max-retries 3), 0 out of retries" in \
        _flat(joined.output)
    _assert_same_outputs(world, "auto")
    recorded = json.loads((world / "c_auto" / "manifest.json").read_text())["ray_cluster"]
    assert recorded["how"] == "joined" and recorded["address"] == cluster.address and recorded["cpus"] == 2


def test_a_worker_killed_in_a_task_is_retried_with_the_same_bytes(world, cluster):
    proc, log = _start(world, "killed", cluster.tmpdir, ["--executor", "ray", "--ray-address", cluster.address])
    killed = None
    while proc.poll() is None and killed is None:
        for pid in cluster.busy():
            os.kill(pid, signal.SIGKILL)
            killed = pid
            break
        time.sleep(0.05)
    run = _wait(proc, log)
    assert killed is not None, f"no task was seen running: {run.output}"
    assert run.returncode == 0, run.output
    assert "1 retried after a lost worker" in _flat(run.output)
    assert pq.read_table(world / "c_killed" / "failures.parquet").num_rows == 0
    _assert_same_outputs(world, "killed")


def test_workers_lost_until_retries_run_out_is_not_bad_input(world, cluster):
    proc, log = _start(world, "lost", cluster.tmpdir,
                       ["--executor", "ray", "--ray-address", cluster.address, "--ray-max-retries", "1"])
    kills = 0
    while proc.poll() is None:
        for pid in cluster.busy():
            try:
                os.kill(pid, signal.SIGKILL)
                kills += 1
            except ProcessLookupError:
                pass
        time.sleep(0.05)
    run = _wait(proc, log)
    text = _flat(run.output)
    assert run.returncode == 4, run.output  # the infrastructure's exit code: not 2 (bad input), not 3
    assert kills >= 4
    assert "error: WorkerLostError: WorkerCrashedError: the Ray worker running this task died" in text
    assert "each of its 2 attempts (--ray-max-retries 1)" in text and "DataFormatError" not in text
    failures = pq.read_table(world / "c_lost" / "failures.parquet").to_pylist()
    assert len(failures) == 4 and {f["error_type"] for f in failures} == {"WorkerLostError"}
    assert all(f["reason"].startswith("WorkerCrashedError: ") for f in failures)


def test_sigint_during_a_run_exits_130_and_leaves_no_task_running(world, cluster):
    proc, log = _start(world, "sigint", cluster.tmpdir, ["--executor", "ray", "--ray-address", "auto"])
    while not cluster.busy():
        assert proc.poll() is None, log.read_text()
        time.sleep(0.05)
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGINT)
    proc.wait(timeout=60)
    took = time.monotonic() - t0
    output = log.read_text()
    assert proc.returncode == 130 and "interrupted (SIGINT)" in output, output
    assert took < 10.0, f"exit took {took:.1f} s"
    deadline = time.monotonic() + SIGNAL_EXIT_WITHIN_S
    while cluster.busy() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not cluster.busy(), "a task of the interrupted run is still running on the cluster"


def test_a_wrong_address_fails_within_the_bound_naming_it(world):
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    empty = _short_tmpdir("cdnone")
    try:
        run = _run(world, "bad", empty, ["--ray-address", f"127.0.0.1:{port}"])
    finally:
        shutil.rmtree(empty, ignore_errors=True)
    text = _flat(run.output)
    assert run.returncode == 2, run.output
    assert run.seconds < BAD_ADDRESS_WITHIN_S, f"took {run.seconds:.1f} s"
    assert f"cannot reach a Ray cluster at 127.0.0.1:{port} (from --ray-address): connection refused" in text
    assert "ray start --head" in text and "ray status" in text and "Traceback" not in run.output


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_while_joining_exits_130_at_once(world, sig):
    """An address that accepts connections but is no Ray cluster: Ray would wait for it for minutes, in a call
    that holds off signals; the command is interrupted within the bound."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(16)
    listener.settimeout(120)
    empty = _short_tmpdir("cdnone")
    try:
        proc, log = _start(world, "joining", empty,
                           ["--executor", "ray", "--ray-address", f"127.0.0.1:{listener.getsockname()[1]}"])
        conn, _ = listener.accept()  # the command's reachability check: it is now joining (ray.init)
        time.sleep(1.0)
        assert proc.poll() is None, log.read_text()
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        proc.wait(timeout=60)
        took = time.monotonic() - t0
        conn.close()
    finally:
        listener.close()
        shutil.rmtree(empty, ignore_errors=True)
    output = log.read_text()
    assert proc.returncode == 130, output
    assert f"interrupted ({signal.Signals(sig).name})" in output
    assert took < SIGNAL_EXIT_WITHIN_S, f"exit took {took:.1f} s"
