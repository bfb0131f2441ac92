"""A progress-reporting protocol, so library code reports progress without printing.

The CLI passes a rich-backed implementation (cddrive_cli.console); library code calls
`progress.start(total, description, unit="logs")`, `progress.advance(n)` and `progress.stop()`.
`unit` names what one step counts (the bar shows its rate as "<unit>/s").
"""
from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def start(self, total: int | None, description: str, unit: str | None = None) -> None: ...

    def advance(self, n: int = 1) -> None: ...

    def stop(self) -> None: ...


class NullProgress:
    """Progress that reports nothing (the default for library calls)."""

    def start(self, total: int | None, description: str, unit: str | None = None) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass

    def stop(self) -> None:
        pass
