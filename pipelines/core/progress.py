"""A progress-reporting protocol, so library code reports progress without printing.

The CLI passes a rich-backed implementation (cddrive_cli.console); library code calls
`progress.start(total, description)`, `progress.advance(n)` and `progress.stop()`.
"""
from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def start(self, total: int | None, description: str) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def stop(self) -> None: ...


class NullProgress:
    """Progress that reports nothing (the default for library calls)."""

    def start(self, total: int | None, description: str) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass

    def stop(self) -> None:
        pass
