"""The process pool as users run it: workers limit their BLAS threads (also when the forkserver imported numpy
before them), and stop at once when the consumer stops early."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from contextlib import closing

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
