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
- that die (killed, e.g. by the out-of-memory killer) break the pool: that task and every one still queued
  come back as `WorkerLostError` (the pool does not retry).

Ray (`kind="ray"`, `connect_ray`):
- which cluster: `ExecutorConfig.ray_address`, resolved as Ray does (`resolve_ray_address`): an explicit address,
  else $RAY_ADDRESS, else the cluster that `ray start` left running on this machine (its address file), else a new
  local cluster that lives as long as the run. `local` always starts a new one; `auto` requires a running one.
  The choice is logged (address, nodes, CPUs) and recorded in the manifests written afterwards (`ray_cluster`).
- the connection is bounded and interruptible: a plain TCP connect to the address (`RAY_CONNECT_TIMEOUT_S`)
  before Ray is asked to join, and `ray.init` itself runs in a helper thread the main thread waits on
  (`RAY_JOIN_TIMEOUT_S` / `RAY_START_TIMEOUT_S`), so a wrong address is a ConfigError within seconds, and
  SIGINT / SIGTERM interrupt the wait at once (Ray's own retries would take many minutes and ignore Ctrl-C).
- tasks lost to the infrastructure (their worker or node died, or was killed for memory) are retried up to
  `ExecutorConfig.max_retries` times; an exception raised by the task itself is never retried. A task out of
  retries comes back as `WorkerLostError` (or `InfrastructureError` for Ray's other system failures), never as
  bad input; the retries are counted and logged when the tasks are done.
"""
from __future__ import annotations

import concurrent.futures as cf
import ctypes
import logging
import multiprocessing as mp
import os
import select
import signal
import socket
import sys
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence, TypeVar

from .errors import ConfigError, InfrastructureError, WorkerLostError

log = logging.getLogger(__name__)

T = TypeVar("T")
EXECUTORS = ("process", "serial", "ray")
#: Variables read by BLAS / OpenMP libraries when they load (set in workers before anything else loads).
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")
#: Seconds a stopped worker gets to clean up (SIGTERM) before it is killed (SIGKILL).
STOP_GRACE_S = 2.0
_PR_SET_PDEATHSIG = 1
#: Retries of a Ray task lost to the infrastructure (worker or node died, killed for memory); Ray's default too.
RAY_MAX_RETRIES = 3
#: Seconds a TCP connect to a Ray cluster's address may take before the address is called unreachable.
RAY_CONNECT_TIMEOUT_S = 10.0
#: Seconds `ray.init` may take to join a reachable cluster / to start a local one.
RAY_JOIN_TIMEOUT_S = 15.0
RAY_START_TIMEOUT_S = 180.0
#: What to do when a Ray cluster cannot be reached (the `fix` of the error).
RAY_CONNECT_FIX = ("start a cluster with `ray start --head` (it prints the address to pass) and check it with "
                   "`ray status`; or leave --ray-address out (and RAY_ADDRESS unset) to start a local cluster for "
                   "this run")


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
    ray_address: the Ray cluster (`resolve_ray_address`): "host:port" of a running cluster's head, "auto" (a
        running cluster: $RAY_ADDRESS, else the one `ray start` left running here; an error when there is
        none), "local" (a new local cluster for the run), or None: Ray's convention, $RAY_ADDRESS, else the
        cluster `ray start` left running here, else a new local cluster.
    threads_per_worker: BLAS / OpenMP threads of each pool worker or Ray task; 0 means cores // workers
        (at least 1), so that the workers together use each core once. A serial run is limited only when
        this is given (then for the duration of the run, in this process).
    max_retries: Ray only: how often a task lost to the infrastructure (its worker or node died, or was
        killed for memory) is run again; exceptions raised by the task itself are never retried.
    """

    kind: str = "process"
    workers: int = 0
    ray_address: str | None = None
    threads_per_worker: int = 0
    max_retries: int = RAY_MAX_RETRIES

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.kind!r}", expected=f"one of {EXECUTORS}")
        if self.workers < 0:
            raise ConfigError(f"workers = {self.workers}", expected="0 (one per core) or a positive count")
        if self.threads_per_worker < 0:
            raise ConfigError(f"threads_per_worker = {self.threads_per_worker}",
                              expected="0 (cores // workers) or a positive count")
        if self.max_retries < 0:
            raise ConfigError(f"max_retries = {self.max_retries}",
                              expected="0 (a task lost to the infrastructure fails at once) or more retries")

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
            except BrokenProcessPool as exc:
                yield task, WorkerLostError(
                    f"BrokenProcessPool: a worker process died (killed, e.g. by the out-of-memory killer, or "
                    f"crashed) while this task was running or queued: {exc}; the process pool does not retry",
                    expected="workers that live until their tasks are done",
                    fix="check the memory (dmesg, the job's limits), then rerun the same command (finished "
                        "outputs are kept), with fewer --workers if memory ran out")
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


# --------------------------------------------------------------------------------------------------
# Ray
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RayTarget:
    """The Ray cluster a run uses.

    address: "host:port" (or "ray://host:port") of a running cluster to join; None: start a local cluster.
    source: where the choice came from, in words (the log line and the errors name it).
    """

    address: str | None
    source: str

    @property
    def joins(self) -> bool:
        return self.address is not None


def ray_address_file(environ: Mapping[str, str] = os.environ) -> Path:
    """Where `ray start` records the address of the cluster it started on this machine (Ray's
    `ray_current_cluster`): `ray/` under $RAY_TMPDIR, else $TMPDIR (Linux), else /tmp, as Ray looks for it."""
    base = environ.get("RAY_TMPDIR") or (environ.get("TMPDIR") if sys.platform.startswith("linux") else None)
    return Path(base or "/tmp") / "ray" / "ray_current_cluster"


def resolve_ray_address(address: str | None, environ: Mapping[str, str] = os.environ,
                        address_file: Path | None = None) -> RayTarget:
    """Which Ray cluster a run uses, by Ray's own convention (that of `ray.init`), decided before Ray is asked.

      "host:port"      that cluster (nothing else is looked at);
      "local"          a new local cluster for this run;
      None             $RAY_ADDRESS when set, else the cluster `ray start` left running on this machine
                       (`ray_address_file`), else a new local cluster;
      "auto"           the same, but with no running cluster to find it is a ConfigError.
    $RAY_ADDRESS may itself be "local" or "auto".

    Raises:
        ConfigError: "auto" and no running cluster recorded.
    """
    raw = (address or "").strip()
    if raw and raw not in ("auto", "local"):
        return RayTarget(raw, "--ray-address")
    if raw == "local":
        return RayTarget(None, "--ray-address local")
    env = (environ.get("RAY_ADDRESS") or "").strip()
    if env and env not in ("auto", "local"):
        return RayTarget(env, "RAY_ADDRESS")
    if env == "local" and not raw:
        return RayTarget(None, "RAY_ADDRESS=local")
    auto = raw == "auto" or env == "auto"
    file = address_file if address_file is not None else ray_address_file(environ)
    try:
        recorded = file.read_text(encoding="utf-8").strip()
    except OSError:
        recorded = ""
    if recorded:
        return RayTarget(recorded, f"the cluster `ray start` left running on this machine, recorded in {file}")
    if auto:
        raise ConfigError(f"--ray-address auto found no running Ray cluster: RAY_ADDRESS is not set and {file} "
                          "does not exist", expected="a cluster started on this machine with `ray start --head`, "
                                                     "or its address in RAY_ADDRESS or --ray-address",
                          fix=RAY_CONNECT_FIX)
    return RayTarget(None, f"no --ray-address, no RAY_ADDRESS and no cluster left running by `ray start` ({file})")


def _host_port(address: str) -> tuple[str, int]:
    raw = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = raw.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ConfigError(f"Ray address {address!r}",
                          expected="host:port of the cluster's head (its GCS port, 6379 unless `ray start --port` "
                                   "chose another), auto or local", fix=RAY_CONNECT_FIX)
    return host.strip("[]"), int(port)


def probe_ray_address(target: RayTarget, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """A plain TCP connect to the cluster's address, so that a wrong one fails in seconds (Ray's own connection
    retries take minutes) and a signal interrupts the wait at once.

    Raises:
        ConfigError: nothing listens there (refused, unknown host, no answer within `timeout_s`).
    """
    if target.address is None:  # a local cluster: nothing to reach
        return
    host, port = _host_port(target.address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return
    except TimeoutError:
        why = f"no answer within {timeout_s:g} s"
    except OSError as exc:
        why = (exc.strerror or str(exc)).lower()
    raise ConfigError(f"cannot reach a Ray cluster at {target.address} (from {target.source}): {why}",
                      expected="the address of a running Ray cluster's head, host:port as `ray status` on the head "
                               "shows it", fix=RAY_CONNECT_FIX)


_RAY_CLUSTER: dict[str, Any] | None = None  # the cluster this process connected to (see `ray_cluster`)


def ray_cluster() -> dict[str, Any] | None:
    """The Ray cluster this process runs its tasks on (address, joined or started, how it was chosen, nodes, CPUs,
    Ray version, max_retries of the last run), or None when it is connected to none: manifests record it."""
    ray = sys.modules.get("ray")
    if _RAY_CLUSTER is None or ray is None or not ray.is_initialized():
        return None
    return dict(_RAY_CLUSTER)


def _import_ray():
    try:
        import ray  # optional extra: pip install 'cddrive[ray]'
    except ImportError as exc:
        raise ConfigError("--executor ray needs Ray installed", fix="pip install 'cddrive[ray]'") from exc
    return ray


class _DropSigtermWarning(logging.Filter):
    """Ray warns that it sets no SIGTERM handler outside the main thread: as it should not (the CLI owns it)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "SIGTERM handler is not set" not in record.getMessage()


def _init_bounded(ray, target: RayTarget):
    """`ray.init` in a helper thread that the main thread waits on, so that the wait is bounded and a signal
    (SIGINT, SIGTERM) interrupts it at once; Ray would otherwise block the main thread, signals included.

    The thread stays parked after a successful init: the processes of a local cluster get the death signal of
    the thread that started them (PR_SET_PDEATHSIG), so it must live as long as the run.
    """
    timeout_s = RAY_JOIN_TIMEOUT_S if target.joins else RAY_START_TIMEOUT_S
    state: dict[str, Any] = {}
    ready = threading.Event()

    def body() -> None:
        try:
            state["context"] = ray.init(address=target.address or "local", log_to_driver=False,
                                        include_dashboard=False, logging_level=logging.WARNING)
        except BaseException as exc:  # handed to the main thread
            state["error"] = exc
        finally:
            ready.set()
        if "context" in state:
            threading.Event().wait()

    ray_log = logging.getLogger("ray._private.worker")
    quiet = _DropSigtermWarning()
    ray_log.addFilter(quiet)
    main = threading.current_thread() is threading.main_thread()
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        threading.Thread(target=body, name="cddrive-ray-init", daemon=True).start()
        finished = ready.wait(timeout_s)
    finally:
        ray_log.removeFilter(quiet)
    # Ray's core worker installs a C-level SIGTERM handler of its own (a stack dump, then abort): give the signals
    # back to the Python handlers they had (the CLI's, which stop the run and exit 130).
    for signum, handler in handlers.items():
        if handler is not None:
            signal.signal(signum, handler)
    if not finished and target.joins:
        raise ConfigError(f"Ray did not finish joining the cluster at {target.address} (from {target.source}) "
                          f"within {timeout_s:g} s: something answers there, but not a Ray cluster's head, or the "
                          "cluster is overloaded",
                          expected="the head's GCS address (host:port, 6379 unless `ray start --port` chose another)",
                          fix=RAY_CONNECT_FIX)
    if not finished:
        raise InfrastructureError(f"starting a local Ray cluster ({target.source}) took more than {timeout_s:g} s",
                                  fix="look at the logs under <temp dir>/ray/session_latest/logs; or start a "
                                      "cluster with `ray start --head` and pass --ray-address auto")
    if "error" in state:
        exc = state["error"]
        what = f"join the cluster at {target.address}" if target.joins else "start a local cluster"
        raise ConfigError(f"Ray could not {what} (from {target.source}): {type(exc).__name__}: {exc}",
                          expected="a running cluster of the same Ray and Python versions as this machine's",
                          fix=RAY_CONNECT_FIX) from exc
    return state["context"]


def connect_ray(address: str | None = None) -> dict[str, Any]:
    """Join or start the Ray cluster of `address` (`resolve_ray_address`), bounded in time and interruptible, and
    log which one (address, nodes, CPUs). A process that is already connected keeps its cluster.

    Returns:
        the record of `ray_cluster()`.
    Raises:
        ConfigError: Ray not installed; the address malformed, unreachable (within `RAY_CONNECT_TIMEOUT_S`), or
            not a cluster that Ray could join (within `RAY_JOIN_TIMEOUT_S`).
        InfrastructureError: a local cluster did not start within `RAY_START_TIMEOUT_S`.
    """
    global _RAY_CLUSTER
    ray = _import_ray()
    if ray.is_initialized() and _RAY_CLUSTER is not None:
        return dict(_RAY_CLUSTER)
    if ray.is_initialized():  # connected by the caller (ray.init before cddrive): use it as it is
        target, how, gcs = RayTarget(None, "ray.init called before this run"), "connected", ""
        try:
            gcs = ray.get_runtime_context().gcs_address
        except Exception:  # pragma: no cover - an older Ray
            pass
    else:
        target = resolve_ray_address(address)
        if target.joins:
            probe_ray_address(target)
        context = _init_bounded(ray, target)
        how = "joined" if target.joins else "started"
        gcs = (getattr(context, "address_info", None) or {}).get("gcs_address") or target.address or ""
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    cpus = int(ray.cluster_resources().get("CPU", 0))
    _RAY_CLUSTER = {"address": gcs, "how": how, "source": target.source, "nodes": nodes, "cpus": cpus,
                    "ray_version": ray.__version__}
    where = {"joined": "joined the Ray cluster at", "started": "started a local Ray cluster at",
             "connected": "using the Ray cluster at"}[how]
    log.info("%s %s (%s): %d node%s, %d CPUs%s", where, gcs, target.source, nodes, "" if nodes == 1 else "s", cpus,
             "; it stops when this command ends" if how == "started" else "")
    return dict(_RAY_CLUSTER)


def _attempt_number() -> int | None:
    """In a Ray task: 0 on its first run, n on its n-th retry (None where Ray does not say)."""
    try:
        import ray
        return int(ray._private.worker.global_worker.core_worker.get_current_task_attempt_number())
    except Exception:  # pragma: no cover - a Ray without it
        return None


def _apply(fn, task, threads: int = 1, cwd: str | None = None):
    """Ray task body: any picklable callable (functions, builtins, partials) applied to one task, in the driver's
    working directory `cwd` where the node has it (so relative paths mean what they meant to the command; a
    cluster started by `ray start` runs its workers elsewhere). Returns (attempt number, result)."""
    if cwd and os.path.isdir(cwd):
        os.chdir(cwd)
    limiter = limit_threads(threads)
    try:
        return _attempt_number(), fn(task)
    finally:
        if limiter is not None:
            limiter.restore_original_limits()


#: Ray's errors for a task whose worker is gone: what happened, in words.
RAY_WORKER_LOST = {"WorkerCrashedError": "the Ray worker running this task died (killed or crashed)",
                   "OutOfMemoryError": "Ray's memory monitor killed the worker running this task (the node ran low "
                                       "on memory)",
                   "NodeDiedError": "the node running this task died",
                   "LocalRayletDiedError": "the raylet of the node running this task died"}


def ray_infrastructure_error(exc: BaseException, max_retries: int) -> InfrastructureError:
    """The typed error of a Ray task that failed for the infrastructure's reasons, not its own (out of retries)."""
    name = type(exc).__name__
    first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
    fix = ("check the cluster (`ray status`; memory), then rerun the same command: finished outputs are kept and "
           "only the rest runs; raise --ray-max-retries if workers are lost often")
    attempts = "its only attempt" if max_retries == 0 else f"each of its {max_retries + 1} attempts"
    if name in RAY_WORKER_LOST:
        return WorkerLostError(f"{name}: {RAY_WORKER_LOST[name]}, on {attempts} (--ray-max-retries {max_retries}); "
                               f"Ray: {first}", fix=fix)
    return InfrastructureError(f"{name}: Ray failed this task for a reason of its own, not the task's; Ray: {first}",
                               fix=fix)


def _run_ray(fn, tasks, config):
    ray = _import_ray()
    cluster = connect_ray(config.ray_address)
    _RAY_CLUSTER["max_retries"] = config.max_retries
    # max_retries: reruns of a task whose worker or node was lost; retry_exceptions=False: the task's own errors
    # are its outcome, never retried.
    remote = ray.remote(num_cpus=1, max_retries=config.max_retries, retry_exceptions=False)(_apply)
    threads = config.threads_per_worker or 1  # one CPU per task, as Ray schedules them
    cwd = os.getcwd()
    pending = {}
    queue = list(tasks)
    limit = config.n_workers if cluster["how"] == "started" else max(config.n_workers, 64)
    n_done = retried = lost = 0
    try:
        while queue or pending:
            while queue and len(pending) < limit:
                task = queue.pop(0)
                pending[remote.remote(fn, task, threads, cwd)] = task
            done, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
            for ref in done:
                task = pending.pop(ref)
                n_done += 1
                try:
                    attempt, value = ray.get(ref)
                except ray.exceptions.RayTaskError as exc:  # raised by the task itself
                    yield task, getattr(exc, "cause", None) or exc
                except ray.exceptions.RayError as exc:  # the infrastructure's: out of retries
                    lost += 1
                    retried += config.max_retries
                    yield task, ray_infrastructure_error(exc, config.max_retries)
                else:
                    retried += attempt or 0
                    yield task, value
        (log.warning if retried or lost else log.info)(
            "Ray: %d tasks done, %d retried after a lost worker (--ray-max-retries %d), %d out of retries", n_done,
            retried, config.max_retries, lost)
    finally:
        for ref in pending:  # stopped early: cancel what is still queued or running
            ray.cancel(ref, force=True)
