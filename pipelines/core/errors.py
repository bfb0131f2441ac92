"""Typed errors. Every message says what was received, what was expected, and how to fix it."""
from __future__ import annotations


class CddriveError(Exception):
    """Base class of every error cddrive raises on purpose (the CLI turns these into exit code 2, the
    infrastructure's into 4)."""

    def __init__(self, what: str, *, expected: str | None = None, fix: str | None = None):
        self.what = what
        self.expected = expected
        self.fix = fix
        parts = [what]
        if expected:
            parts.append(f"expected: {expected}")
        if fix:
            parts.append(f"fix: {fix}")
        super().__init__("; ".join(parts))


class ConfigError(CddriveError):
    """A configuration value or flag is invalid or inconsistent."""


class DataFormatError(CddriveError):
    """A file exists but its content is not what the format says (corrupt, truncated, wrong keys)."""


class MissingDataError(CddriveError):
    """A file or directory the run needs does not exist (logs, maps, a split, a stage's output)."""


class MissingMapError(MissingDataError):
    """A nuPlan map location cannot be found under the maps root."""


class InvalidTrajectoryError(CddriveError):
    """Poses are NaN/inf or mis-shaped for their stated sampling."""


class ManifestMismatchError(CddriveError):
    """An input produced by an earlier stage does not match what this stage needs."""


class EmptySelectionError(CddriveError):
    """A filter, split or selection matched nothing."""


class InfrastructureError(CddriveError):
    """The machinery running the work failed, not its input: a worker or node lost, a task out of retries, a
    worker killed for memory, a cluster that did not start. The CLI exits 4; a rerun resumes."""


class WorkerLostError(InfrastructureError):
    """A worker (a pool process or a Ray worker) died while running a task: killed (e.g. for memory), crashed, or
    its node lost; Ray retried the task `max_retries` times first."""
