"""The process pool as users run it: workers limit their BLAS threads (also when the forkserver imported numpy
before them), stop at once when the consumer stops early, and a killed worker is a lost worker (not bad input);
Ray's address by Ray's convention, a wrong one refused in seconds, Ray's system errors typed as the
infrastructure's (without a Ray cluster: those runs are in tests/cli/test_cli_ray.py)."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from contextlib import closing
from pathlib import Path

import pytest

from pipelines.core.executors import ExecutorConfig, available_cores, run_tasks

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_pool_workers_limit_blas_threads_even_when_numpy_loaded_first(tmp_path):
    """A main module importing numpy first (as `cddrive` does): the forkserver preloads it, so OpenBLAS is loaded
    in every worker before the pool's initializer runs; threadpoolctl must still bring it to cores // workers."""
    pytest.importorskip("threadpoolctl")
    script = tmp_path / "main.py"
    script.write_text(textwrap.dedent("""
        import numpy  # loaded before any worker exists
        import sys
        from pipelines.core.executors import ExecutorConfig, available_cores, run_tasks

        def blas_threads(_):
            import os
            from threadpoolctl import threadpool_info
            return os.getpid(), sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})

        if __name__ == "__main__":
            for _, (pid, threads) in run_tasks(blas_threads, range(4), ExecutorConfig(workers=2)):
                print(pid, threads)
    """))
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}  # as a user runs it
    env["PYTHONPATH"] = REPO
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.split("\n")[:-1]
    assert len(lines) == 4
    expected = max(1, available_cores() // 2)
    assert all(line.split(" ", 1)[1] == f"[{expected}]" for line in lines), res.stdout


def _pid_after(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def test_closing_the_results_stops_the_pool_at_once():
    tasks = [0.0] + [30.0] * 5  # one quick task, then tasks that would run for minutes
    t0 = time.monotonic()
    with closing(run_tasks(_pid_after, tasks, ExecutorConfig(workers=2))) as results:
        _, first = next(iter(results))
    took = time.monotonic() - t0
    assert took < 25, f"closing waited {took:.1f} s for running tasks"
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            os.kill(first, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"worker {first} still alive after the pool was stopped")


def test_thread_budget_per_worker():
    cores = available_cores()
    assert 1 <= cores <= (os.cpu_count() or 1)
    assert ExecutorConfig(workers=2).worker_threads(2) == max(1, cores // 2)
    assert ExecutorConfig(workers=2, threads_per_worker=3).worker_threads(2) == 3
    assert ExecutorConfig().worker_threads(cores * 4) == 1


def _blas_threads(_):
    from threadpoolctl import threadpool_info
    return sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"})


def test_serial_runs_are_limited_only_when_asked():
    pytest.importorskip("threadpoolctl")
    import numpy  # noqa: F401  (BLAS loaded)
    before = _blas_threads(None)
    limited = dict(run_tasks(_blas_threads, [0], ExecutorConfig(kind="serial", threads_per_worker=1)))
    assert limited[0] in ([1], [])
    assert _blas_threads(None) == before  # restored after the run
    assert dict(run_tasks(_blas_threads, [0], ExecutorConfig(kind="serial")))[0] == before


# --------------------------------------------------------------------------------------------------
# lost workers and Ray's address (issue 30); the runs on a real Ray cluster are in tests/cli/test_cli_ray.py
# --------------------------------------------------------------------------------------------------

def _die(x: int) -> int:
    if x == 1:
        os.kill(os.getpid(), 9)  # as the out-of-memory killer would
    time.sleep(0.5)
    return x


def test_a_killed_pool_worker_is_a_lost_worker_not_bad_input():
    from pipelines.core.errors import InfrastructureError, WorkerLostError

    out = dict(run_tasks(_die, [0, 1, 2, 3], ExecutorConfig(workers=2)))
    lost = [v for v in out.values() if isinstance(v, BaseException)]
    assert lost and all(isinstance(v, WorkerLostError) and isinstance(v, InfrastructureError) for v in lost)
    assert str(lost[0]).startswith("BrokenProcessPool: a worker process died")
    assert "fix: check the memory" in str(lost[0])


def test_ray_address_follows_rays_convention(tmp_path):
    from pipelines.core.errors import ConfigError
    from pipelines.core.executors import ray_address_file, resolve_ray_address

    none = tmp_path / "nothing"
    recorded = tmp_path / "ray_current_cluster"
    recorded.write_text("10.0.0.5:6379\n")
    # an explicit address wins over everything; `local` always starts a new cluster
    assert resolve_ray_address("h:1", {"RAY_ADDRESS": "e:2"}, recorded).address == "h:1"
    assert resolve_ray_address("local", {"RAY_ADDRESS": "e:2"}, recorded).address is None
    # no address: RAY_ADDRESS, then the cluster `ray start` left running, then a new local one
    assert resolve_ray_address(None, {"RAY_ADDRESS": "e:2"}, recorded).address == "e:2"
    left = resolve_ray_address(None, {}, recorded)
    assert left.address == "10.0.0.5:6379" and "`ray start` left running" in left.source
    new = resolve_ray_address(None, {}, none)
    assert new.address is None and not new.joins and "no RAY_ADDRESS" in new.source
    assert resolve_ray_address(None, {"RAY_ADDRESS": "local"}, recorded).address is None
    # auto: a running cluster or an error saying how to start one
    assert resolve_ray_address("auto", {}, recorded).address == "10.0.0.5:6379"
    with pytest.raises(ConfigError, match="found no running Ray cluster.*ray start --head"):
        resolve_ray_address("auto", {}, none)
    # where `ray start` records it, as Ray looks for it
    assert ray_address_file({"RAY_TMPDIR": "/x"}) == Path("/x/ray/ray_current_cluster")


def test_an_unreachable_ray_address_is_a_config_error_at_once():
    import socket

    from pipelines.core.errors import ConfigError
    from pipelines.core.executors import RayTarget, probe_ray_address

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as info:
        probe_ray_address(RayTarget(f"127.0.0.1:{port}", "--ray-address"))
    assert time.monotonic() - t0 < 5
    text = str(info.value)
    assert f"cannot reach a Ray cluster at 127.0.0.1:{port} (from --ray-address): connection refused" in text
    assert "ray start --head" in text and "ray status" in text
    with pytest.raises(ConfigError, match="expected: host:port"):
        probe_ray_address(RayTarget("headnode", "RAY_ADDRESS"))
    with socket.socket() as s:  # something listening passes the check
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        probe_ray_address(RayTarget(f"127.0.0.1:{s.getsockname()[1]}", "--ray-address"))


def test_ray_missing_is_one_config_error_with_the_fix(monkeypatch):
    from pipelines.core.errors import ConfigError

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ConfigError, match=r"needs Ray installed; fix: pip install 'cddrive\[ray\]'"):
        list(run_tasks(abs, [1, 2], ExecutorConfig(kind="ray")))


def test_rays_system_errors_become_infrastructure_errors():
    from pipelines.core.errors import InfrastructureError, WorkerLostError
    from pipelines.core.executors import ray_infrastructure_error

    WorkerCrashedError = type("WorkerCrashedError", (Exception,), {})  # Ray's names, without Ray
    ObjectLostError = type("ObjectLostError", (Exception,), {})
    lost = ray_infrastructure_error(WorkerCrashedError("The worker died unexpectedly.\nmore"), 3)
    assert isinstance(lost, WorkerLostError)
    assert str(lost).startswith("WorkerCrashedError: the Ray worker running this task died (killed or crashed), on "
                                "each of its 4 attempts (--ray-max-retries 3); Ray: The worker died unexpectedly.")
    assert "only attempt" in str(ray_infrastructure_error(WorkerCrashedError("x"), 0))
    other = ray_infrastructure_error(ObjectLostError("gone"), 3)
    assert type(other) is InfrastructureError and str(other).startswith("ObjectLostError: ")
    with pytest.raises(Exception, match="max_retries = -1"):
        ExecutorConfig(max_retries=-1)
