"""Run independent tasks (shards, usually one per log) serially, in a local process pool, or on Ray.

`run_tasks` yields `(task, outcome)` as tasks finish, where outcome is the function's return value or
the exception it raised (exceptions never kill the run: the caller records them as failures and
decides whether to stop, e.g. for `--fail-fast`). Ray is an optional extra, imported only when asked.
Consume it with `contextlib.closing(run_tasks(...))` so that an exception or an interrupt in the caller
stops the pool at once.

Process-pool workers:
- limit their own BLAS / OpenMP thread pools to `threads_per_worker` (default: cores // workers, at least
  1) with threadpoolctl, plus the usual environment variables for libraries loaded later. The environment
  alone is not enough: the forkserver imports the main module (and numpy with it) before any worker starts,
  and OpenBLAS reads its variables only when it is loaded. Ray tasks get the same limit.
- die with the process that started the pool: a watchdog thread waits on that process (a pidfd on Linux,
  polling elsewhere) and terminates the worker when it is gone, and on Linux the parent-death signal
  (PR_SET_PDEATHSIG) covers the death of the forkserver. So `kill -9` of a run leaves no worker behind, and
  then the forkserver and the resource tracker exit by themselves (their last clients are gone).
- ignore SIGINT (Ctrl-C reaches the whole process group; the parent decides) and turn SIGTERM into a clean
  exit: the task's cleanup (`finally`, the atomic writers' temporary files) runs, then the process exits.
- are stopped by the parent when it stops early (an exception, KeyboardInterrupt, SIGTERM turned into one by
  the CLI, or the consumer closing the generator): queued tasks are cancelled, running workers get SIGTERM
  and, after `STOP_GRACE_S`, SIGKILL. Finished tasks' outputs stay; nothing waits for the rest.
"""
from __future__ import annotations

import concurrent.futures as cf
import ctypes
import logging
import multiprocessing as mp
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence, TypeVar

from .errors import ConfigError

log = logging.getLogger(__name__)

T = TypeVar("T")
EXECUTORS = ("process", "serial", "ray")
#: Variables read by BLAS / OpenMP libraries when they load (set in workers before anything else loads).
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
#: Seconds a stopped worker gets to clean up (SIGTERM) before it is killed (SIGKILL).
STOP_GRACE_S = 2.0
_PR_SET_PDEATHSIG = 1


def available_cores() -> int:
    """CPU cores this process may run on: its affinity mask where the OS has one (taskset, a SLURM or container
    cpuset), else every core of the machine."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


@dataclass(frozen=True)
class ExecutorConfig:
    """How to run tasks.

    kind: "process" (local process pool, the default), "serial" (in this process) or "ray".
    workers: processes (or Ray tasks in flight); 0 means one per available core (`available_cores`).
    ray_address: address of a running Ray cluster to join (None starts a local one).
    threads_per_worker: BLAS / OpenMP threads of each pool worker or Ray task; 0 means cores // workers
        (at least 1), so that the workers together use each core once. A serial run is limited only when
        this is given (then for the duration of the run, in this process).
    """

    kind: str = "process"
    workers: int = 0
    ray_address: str | None = None
    threads_per_worker: int = 0

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.kind!r}", expected=f"one of {EXECUTORS}")
        if self.workers < 0:
            raise ConfigError(f"workers = {self.workers}", expected="0 (one per core) or a positive count")
        if self.threads_per_worker < 0:
            raise ConfigError(f"threads_per_worker = {self.threads_per_worker}",
                              expected="0 (cores // workers) or a positive count")

    @property
    def n_workers(self) -> int:
        return self.workers or available_cores()

    def worker_threads(self, workers: int) -> int:
        """Threads each of `workers` pool workers may use."""
        return self.threads_per_worker or max(1, available_cores() // max(1, workers))


def run_tasks(fn: Callable[[T], Any], tasks: Sequence[T], config: ExecutorConfig = ExecutorConfig(),
              ) -> Iterator[tuple[T, Any]]:
    """Apply `fn` to every task; yield (task, result-or-exception) in completion order.

    Args:
        fn: a module-level (picklable) function of one task.
        tasks: the tasks (picklable).
        config: which executor and how many workers.
    Close the generator (`contextlib.closing`) when stopping early: that cancels what has not finished.
    """
    tasks = list(tasks)
    if not tasks:
        return
    kind = config.kind
    if kind == "process" and (config.n_workers == 1 or len(tasks) == 1):
        kind = "serial"
    if kind == "serial":
        limiter = limit_threads(config.threads_per_worker, env=False) if config.threads_per_worker else None
        try:
            for task in tasks:
                try:
                    yield task, fn(task)
                except Exception as exc:  # recorded by the caller
                    yield task, exc
        finally:
            if limiter is not None:
                limiter.restore_original_limits()
    elif kind == "process":
        workers = min(config.n_workers, len(tasks))
        yield from _run_pool(fn, tasks, workers, config.worker_threads(workers))
    else:
        yield from _run_ray(fn, tasks, config)


# --------------------------------------------------------------------------------------------------
# worker side
# --------------------------------------------------------------------------------------------------

class _Terminated(SystemExit):
    """Raised in a worker by SIGTERM: unwinds the running task (its cleanup runs), then the worker exits."""


def _on_sigterm(signum, frame):  # noqa: ARG001
    raise _Terminated(128 + signum)


def limit_threads(n: int, *, env: bool = True) -> Any:
    """Limit this process's BLAS / OpenMP pools to `n` threads: those loaded now (threadpoolctl) and, with
    `env`, those loaded later (the `*_NUM_THREADS` variables; for worker processes, not for the caller's).

    Returns:
        The threadpoolctl limiter (keep it alive; `restore_original_limits()` undoes it), or None when
        threadpoolctl is not installed.
    """
    if env:
        for var in THREAD_ENV_VARS:
            os.environ[var] = str(n)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(n)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency of scikit-learn, installed with cddrive
        return None
    return threadpool_limits(limits=n)


def _set_parent_death_signal(signum: int) -> None:
    """Linux: receive `signum` when the parent process (the forkserver, or the pool's process) dies."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signum, 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - no prctl: the watchdog alone covers it
        pass


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _wait_for_exit(pid: int) -> None:
    """Block until process `pid` has exited (pidfd on Linux >= 5.3, else polling every 0.5 s)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    except (AttributeError, OSError):
        while _pid_alive(pid):
            time.sleep(0.5)
        return
    try:
        select.select([fd], [], [])
    finally:
        os.close(fd)


def _watchdog(owner_pid: int) -> None:
    _wait_for_exit(owner_pid)
    os.kill(os.getpid(), signal.SIGTERM)  # the same clean exit as a stop by the owner
    time.sleep(STOP_GRACE_S)
    os._exit(128 + signal.SIGTERM)


_LIMITER: Any = None  # a worker's thread limiter, kept alive for the worker's life


def _init_worker(owner_pid: int, threads: int) -> None:
    """Pool worker start-up: signals, parent-death handling, thread limits."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    _set_parent_death_signal(signal.SIGTERM)
    if not _pid_alive(owner_pid):  # the owner died before this worker started
        os._exit(128 + signal.SIGTERM)
    threading.Thread(target=_watchdog, args=(owner_pid,), name="cddrive-owner-watchdog", daemon=True).start()
    global _LIMITER
    _LIMITER = limit_threads(threads)


def _call(fn: Callable[[T], Any], task: T) -> Any:
    """Worker body of one task: a SIGTERM ends the worker once the task's own cleanup has run."""
    try:
        return fn(task)
    except _Terminated as exc:
        os._exit(exc.code)


# --------------------------------------------------------------------------------------------------
# parent side
# --------------------------------------------------------------------------------------------------

def _mp_context():
    return mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")


def _run_pool(fn, tasks, workers: int, threads: int):
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context(), initializer=_init_worker,
                                  initargs=(os.getpid(), threads))
    futures: dict[cf.Future, Any] = {}
    finished = False
    try:
        for task in tasks:
            futures[pool.submit(_call, fn, task)] = task
        for fut in cf.as_completed(futures):
            task = futures[fut]
            try:
                yield task, fut.result()
            except Exception as exc:
                yield task, exc
        finished = True
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:
            stop_pool(pool, futures)


def stop_pool(pool: cf.ProcessPoolExecutor, futures=()) -> None:
    """Stop a pool now: cancel queued tasks, SIGTERM the workers, SIGKILL those alive after STOP_GRACE_S."""
    for fut in futures:
        fut.cancel()
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in processes:
        if p.is_alive():
            log.debug("worker %s did not stop within %.1f s; killing it", p.pid, STOP_GRACE_S)
            p.kill()
            p.join(1.0)
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None:
        manager.join(STOP_GRACE_S)


def _apply(fn, task, threads: int = 1):
    """Ray task body: any picklable callable (functions, builtins, partials) applied to one task."""
    limiter = limit_threads(threads)
    try:
        return fn(task)
    finally:
        if limiter is not None:
            limiter.restore_original_limits()


def _run_ray(fn, tasks, config):
    try:
        import ray  # optional extra: pip install 'cddrive[ray]'
    except ImportError as exc:
        raise ConfigError("--executor ray needs Ray installed", fix="pip install 'cddrive[ray]'") from exc
    if not ray.is_initialized():
        ray.init(address=config.ray_address, ignore_reinit_error=True, log_to_driver=False,
                 include_dashboard=False)
    remote = ray.remote(num_cpus=1)(_apply)
    threads = config.threads_per_worker or 1  # one CPU per task, as Ray schedules them
    pending = {}
    queue = list(tasks)
    limit = config.n_workers if config.ray_address is None else max(config.n_workers, 64)
    try:
        while queue or pending:
            while queue and len(pending) < limit:
                task = queue.pop(0)
                pending[remote.remote(fn, task, threads)] = task
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    yield task, ray.get(ref)
                except Exception as exc:
                    yield task, getattr(exc, "cause", None) or exc
    finally:
        for ref in pending:  # stopped early: cancel what is still queued or running
            ray.cancel(ref, force=True)
