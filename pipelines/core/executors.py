"""Run independent tasks (shards, usually one per log) serially, in a local process pool, or on Ray.

`run_tasks` yields `(task, outcome)` as tasks finish, where outcome is the function's return value or
the exception it raised (exceptions never kill the run: the caller records them as failures and
decides whether to stop, e.g. for `--fail-fast`). Ray is an optional extra, imported only when asked.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence, TypeVar

from .errors import ConfigError

T = TypeVar("T")
EXECUTORS = ("process", "serial", "ray")


@dataclass(frozen=True)
class ExecutorConfig:
    """How to run tasks.

    kind: "process" (local process pool, the default), "serial" (in this process) or "ray".
    workers: processes (or Ray tasks in flight); 0 means one per CPU core.
    ray_address: address of a running Ray cluster to join (None starts a local one).
    """

    kind: str = "process"
    workers: int = 0
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise ConfigError(f"unknown executor {self.kind!r}", expected=f"one of {EXECUTORS}")
        if self.workers < 0:
            raise ConfigError(f"workers = {self.workers}", expected="0 (one per core) or a positive count")

    @property
    def n_workers(self) -> int:
        return self.workers or (os.cpu_count() or 1)


def run_tasks(fn: Callable[[T], Any], tasks: Sequence[T], config: ExecutorConfig = ExecutorConfig(),
              ) -> Iterator[tuple[T, Any]]:
    """Apply `fn` to every task; yield (task, result-or-exception) in completion order.

    Args:
        fn: a module-level (picklable) function of one task.
        tasks: the tasks (picklable).
        config: which executor and how many workers.
    """
    tasks = list(tasks)
    if not tasks:
        return
    kind = config.kind
    if kind == "process" and (config.n_workers == 1 or len(tasks) == 1):
        kind = "serial"
    if kind == "serial":
        for task in tasks:
            try:
                yield task, fn(task)
            except Exception as exc:  # recorded by the caller
                yield task, exc
    elif kind == "process":
        yield from _run_pool(fn, tasks, min(config.n_workers, len(tasks)))
    else:
        yield from _run_ray(fn, tasks, config)


def _run_pool(fn, tasks, workers):
    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = {pool.submit(fn, task): task for task in tasks}
        try:
            for fut in cf.as_completed(futures):
                task = futures[fut]
                try:
                    yield task, fut.result()
                except Exception as exc:
                    yield task, exc
        finally:
            for fut in futures:
                fut.cancel()


def _apply(fn, task):
    """Ray task body: any picklable callable (functions, builtins, partials) applied to one task."""
    return fn(task)


def _run_ray(fn, tasks, config):
    try:
        import ray  # optional extra: pip install 'cddrive[ray]'
    except ImportError as exc:
        raise ConfigError("--executor ray needs Ray installed", fix="pip install 'cddrive[ray]'") from exc
    if not ray.is_initialized():
        ray.init(address=config.ray_address, ignore_reinit_error=True, log_to_driver=False,
                 include_dashboard=False)
    remote = ray.remote(num_cpus=1)(_apply)
    pending = {}
    queue = list(tasks)
    limit = config.n_workers if config.ray_address is None else max(config.n_workers, 64)
    while queue or pending:
        while queue and len(pending) < limit:
            task = queue.pop(0)
            pending[remote.remote(fn, task)] = task
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            task = pending.pop(ref)
            try:
                yield task, ray.get(ref)
            except Exception as exc:
                yield task, getattr(exc, "cause", None) or exc
