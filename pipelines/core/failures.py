"""Recording failed inputs: nothing is dropped silently.

A failure names the item (a log file, a scene token), the stage, the error type and the message.
Stages collect them and write `failures.parquet` next to their outputs; the CLI summary shows them.

How many failures a run may have before it counts as failed is a `FailureBudget` (`--max-failures`):
a count (`10`) or a percentage of the attempted items (`2%`). When no item succeeded at all, stages raise
`no_success_error` instead: the first failure's error, as its headline.

A failure is bad input unless its type says otherwise: the executors record tasks lost to the infrastructure (a
worker or node died, a task out of Ray's retries, a worker killed for memory) as `WorkerLostError` /
`InfrastructureError`, and `is_infrastructure` tells those apart (the CLI exits 4 for them, not 2 or 3).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from .atomic import atomic_path
from .errors import CddriveError, ConfigError, DataFormatError, InfrastructureError, WorkerLostError

FAILURES_NAME = "failures.parquet"
FAILURE_SCHEMA = pa.schema([("stage", pa.string()), ("item", pa.string()), ("error_type", pa.string()),
                            ("reason", pa.string())])


@dataclass(frozen=True)
class Failure:
    stage: str
    item: str
    error_type: str
    reason: str

    @classmethod
    def from_exception(cls, stage: str, item: str, exc: BaseException) -> "Failure":
        return cls(stage=stage, item=str(item), error_type=type(exc).__name__, reason=str(exc))


def write_failures(path: str | Path, failures: Iterable[Failure]) -> Path:
    """Write failures to a Parquet file atomically (an empty table when there are none)."""
    failures = list(failures)
    table = pa.table({name: [getattr(f, name) for f in failures] for name in FAILURE_SCHEMA.names},
                     schema=FAILURE_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)


def read_failures(path: str | Path) -> list[Failure]:
    table = pq.read_table(path)
    return [Failure(**row) for row in table.to_pylist()]


def _error_classes() -> dict[str, type[CddriveError]]:
    """Every CddriveError subclass defined so far (ours in any package), by class name."""
    out: dict[str, type[CddriveError]] = {}
    todo = [CddriveError]
    while todo:
        cls = todo.pop()
        out.setdefault(cls.__name__, cls)
        todo.extend(cls.__subclasses__())
    return out


#: Types other than ours that mean a lost worker, as failures files of older runs recorded them.
_WORKER_LOST_TYPES = ("BrokenProcessPool", "WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError")


def _error_class(failure: Failure) -> type[CddriveError]:
    if failure.error_type in _WORKER_LOST_TYPES:
        return WorkerLostError
    return _error_classes().get(failure.error_type, DataFormatError)


def is_infrastructure(failure: Failure) -> bool:
    """Whether the failure is the infrastructure's (a lost worker or node, a task out of retries), not its input's."""
    return issubclass(_error_class(failure), InfrastructureError)


def error_of(failure: Failure, note: str = "") -> CddriveError:
    """A typed error standing for a recorded failure: the same class when it is one of ours (a lost worker's
    when it names one: `WorkerLostError`; anything else is DataFormatError) and the failure's reason as its
    message (it already holds its expected / fix parts), followed by `note`."""
    cls = _error_class(failure)
    reason = failure.reason
    if cls is not _error_classes().get(failure.error_type) and not reason.startswith(failure.error_type):
        reason = f"{failure.error_type}: {reason}"  # name the recorded type when the class is not it
    return cls(reason + (f" ({note})" if note else ""))


def no_success_error(failures: Sequence[Failure], what: str, listed_in: str | Path | None = None) -> CddriveError:
    """The error of a run in which every item failed: the first failure's error, its message the headline.

    Args:
        failures: the recorded failures (at least one).
        what: one item, singular ("scene", "log").
        listed_in: where all failures are written (named in the message).
    """
    where = f", all listed in {listed_in}" if listed_in else ""
    return error_of(failures[0], f"no {what} succeeded: {len(failures)} failure(s){where}")


@dataclass(frozen=True)
class FailureBudget:
    """How many failed items a run may have and still succeed: a count, or a fraction of the attempted items.

    count: at most this many failures (None: no count limit); fraction: at most this share of the attempted
    items (None: no share limit). The default, count 0, fails a run on its first failure.
    """

    count: int | None = 0
    fraction: float | None = None

    def __post_init__(self) -> None:
        if self.count is not None and self.count < 0:
            raise ConfigError(f"max failures = {self.count}", expected=">= 0")
        if self.fraction is not None and not 0.0 <= self.fraction <= 1.0:
            raise ConfigError(f"max failures = {self.fraction:.2%}", expected="0% to 100%")

    @classmethod
    def parse(cls, text: str | int) -> "FailureBudget":
        """`"10"` (at most 10 failures) or `"2%"` / `"2.5%"` (at most that share of the attempted items)."""
        raw = str(text).strip()
        try:
            if raw.endswith("%"):
                return cls(count=None, fraction=float(raw[:-1]) / 100.0)
            return cls(count=int(raw))
        except ValueError:
            raise ConfigError(f"--max-failures {raw!r}", expected="a count such as 10 or a percentage such as 2%",
                              fix="pass --max-failures 0 (the default: any failure fails the run), 10, or 2%") from None

    def allowed(self, n_attempted: int) -> int:
        """The most failures allowed among `n_attempted` items."""
        limits = [n_attempted]
        if self.count is not None:
            limits.append(self.count)
        if self.fraction is not None:
            limits.append(math.floor(self.fraction * n_attempted + 1e-9))
        return min(limits)

    def exceeded(self, n_failed: int, n_attempted: int) -> bool:
        return n_failed > self.allowed(n_attempted)

    def __str__(self) -> str:
        return f"{self.fraction * 100:g}%" if self.fraction is not None else str(self.count)
