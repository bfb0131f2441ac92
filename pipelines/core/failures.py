"""Recording failed inputs: nothing is dropped silently.

A failure names the item (a log file, a scene token), the stage, the error type and the message.
Stages collect them and write `failures.parquet` next to their outputs; the CLI summary shows them.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from .atomic import atomic_path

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
