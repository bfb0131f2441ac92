"""The CLI's rich consoles (results to stdout, progress and logs to stderr), exit codes and shared rendering.

Exit codes (every command; README "Exit codes"):
    0    success (failures, if any, within --max-failures)
    1    an unexpected error (a bug: the traceback is printed)
    2    bad input or usage: a typed error naming the file, value or scene -- including a run in which no
         item succeeded (the first failure is the headline)
    3    the run finished and wrote its outputs, but more items failed than --max-failures allows
    4    the infrastructure failed, not the input: a worker or node lost (Ray out of retries, a pool worker
         killed, e.g. for memory), or a local Ray cluster that did not start; finished outputs are kept and
         rerunning the same command does the rest. --max-failures does not cover these items.
    130  interrupted by SIGINT or SIGTERM (finished shards are kept; rerunning resumes where a stage can)
"""
from __future__ import annotations

import contextlib
import csv
import functools
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgressBar, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.table import Table
from rich.text import Text

from pipelines.core.errors import CddriveError, InfrastructureError
from pipelines.core.failures import FailureBudget, is_infrastructure
from pipelines.evaluate.tables import Table as MetricTable, display_rows, table_blocks, table_note

out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)
F = TypeVar("F", bound=Callable[..., Any])

EXIT_BAD_INPUT = 2
EXIT_FAILURES = 3
EXIT_INFRASTRUCTURE = 4
EXIT_INTERRUPTED = 130


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(message)s",
                        handlers=[RichHandler(console=err, show_path=False, show_time=False)], force=True)


class RichProgress:
    """`pipelines.core.progress.Progress` on a rich progress bar (stderr), with rate and ETA.

    The bar is transient: when it completes it is replaced by one line (what, count, seconds); when it is
    stopped early (an error, an interrupt) it is removed, so no half-drawn bar sits above the message.
    """

    def __init__(self, unit: str = "items") -> None:
        self.default_unit = unit
        self.unit = unit
        self._bar: RichProgressBar | None = None
        self._task = None
        self._t0 = 0.0

    def start(self, total: int | None, description: str, unit: str | None = None) -> None:
        self.stop()
        self.unit = unit or self.default_unit
        self._bar = RichProgressBar(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
            console=err, transient=True, disable=not err.is_terminal and total is None)
        self._bar.start()
        self._task = self._bar.add_task(escape(description), total=total, rate="")
        self._t0 = time.perf_counter()

    def advance(self, n: int = 1) -> None:
        if self._bar is None:
            return
        self._bar.advance(self._task, n)
        speed = self._bar.tasks[0].speed
        if speed:
            self._bar.update(self._task, rate=f"{speed:,.1f} {self.unit}/s")

    def stop(self) -> None:
        if self._bar is None:
            return
        task = self._bar.tasks[0]
        self._bar.stop()
        self._bar = None
        if task.total and task.completed >= task.total:
            seconds = time.perf_counter() - self._t0
            err.print(f"{task.description}: {int(task.completed)} {self.unit} in {seconds:.1f} s", highlight=False)


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM received by the CLI (raised in the main thread by its handler)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


#: the signal `interrupts_as_exceptions` last turned into an exception (None before any)
received_signal: list[int | None] = [None]


@contextlib.contextmanager
def interrupts_as_exceptions() -> Iterator[None]:
    """Within the block, the first SIGTERM or SIGINT raises `Interrupted` (stages then stop their workers and
    keep what is finished); a second one exits at once (workers notice their parent is gone and exit too).

    A SIGINT that the process inherited as ignored (a background job of a shell script) stays ignored.
    Outside the main thread (no signal handlers there) the block runs unchanged. The signal received is kept in
    `received_signal` (Ray turns any exception of a handler run inside its calls into a plain KeyboardInterrupt).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    state = {"fired": False}
    received_signal[0] = None

    def handler(signum, frame):  # noqa: ARG001
        if state["fired"]:
            os._exit(EXIT_INTERRUPTED)
        state["fired"] = True
        received_signal[0] = signum
        raise Interrupted(signum)

    wanted = [signal.SIGTERM]
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        wanted.append(signal.SIGINT)
    previous = {s: signal.signal(s, handler) for s in wanted}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


DEFAULT_INTERRUPT_NOTE = "no half-written output was left"


def handle_errors(fn: F | None = None, *, on_interrupt: str = DEFAULT_INTERRUPT_NOTE) -> Any:
    """Decorator of a command: CddriveError -> its message and exit 2 (no traceback), InfrastructureError (a lost
    worker, ...) -> exit 4; SIGINT / SIGTERM -> exit 130 with `on_interrupt` (what was kept, whether a rerun
    resumes). Use as `@handle_errors` or `@handle_errors(on_interrupt="...")`."""

    def decorate(func: F) -> F:
        @functools.wraps(func)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            try:
                with interrupts_as_exceptions():
                    return func(*args, **kwargs)
            except CddriveError as exc:
                err.print(f"[bold red]error[/]: {type(exc).__name__}: {escape(str(exc))}", highlight=False)
                infra = isinstance(exc, InfrastructureError)
                raise typer.Exit(code=EXIT_INFRASTRUCTURE if infra else EXIT_BAD_INPUT) from None
            except KeyboardInterrupt as exc:
                if isinstance(exc, Interrupted):
                    name = exc.args[0]
                else:  # a plain KeyboardInterrupt: Ctrl-C, or our exception re-raised as one by Ray
                    name = signal.Signals(received_signal[0] or signal.SIGINT).name
                err.print(f"[yellow]interrupted[/] ({name}): {escape(on_interrupt)}", highlight=False)
                raise typer.Exit(code=EXIT_INTERRUPTED) from None

        return wrapper  # type: ignore[return-value]

    return decorate(fn) if fn is not None else decorate


def exit_on_failures(n_failed: int, n_attempted: int, budget: FailureBudget, what: str = "scenes",
                     failures: Sequence[Any] = ()) -> None:
    """Exit 4 (after the outputs were written) when any of `failures` is the infrastructure's (a lost worker: not
    the input's, so --max-failures does not cover it, and a rerun does the rest); else exit 3 when more items
    failed than `--max-failures` allows."""
    lost = [f for f in failures if is_infrastructure(f)]
    if lost:
        first = lost[0]
        err.print(f"[bold red]{len(lost)} item(s) ({n_attempted} {what} attempted) were lost to the infrastructure, "
                  f"not their input: {first.error_type}: {escape(first.reason)}[/] ({escape(first.item)}; exit code "
                  f"{EXIT_INFRASTRUCTURE}). Finished outputs are kept: rerun the same command to do the rest.",
                  highlight=False)
        raise typer.Exit(code=EXIT_INFRASTRUCTURE)
    if budget.exceeded(n_failed, n_attempted):
        err.print(f"[bold red]{n_failed} of {n_attempted} {what} failed[/], more than --max-failures {budget} "
                  f"allows ({budget.allowed(n_attempted)}): exit code {EXIT_FAILURES}. The outputs hold the "
                  "others; pass --max-failures N or P% to accept failures.", highlight=False)
        raise typer.Exit(code=EXIT_FAILURES)


def print_path(label: str, path: str | Path | None) -> None:
    """Print `label: path` on stdout, only for a path that exists (nothing is named that was not written)."""
    if path is not None and Path(path).exists():
        out.print(f"{label}: {escape(str(path))}", highlight=False)


def render_table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]], *,
                 csv_path: str | Path | None = None, markdown_path: str | Path | None = None) -> None:
    """Print a rich table to stdout and optionally write the same rows as CSV and Markdown."""
    rows = [list(r) for r in rows]
    table = Table(title=escape(title))
    for c in columns:
        table.add_column(escape(str(c)), justify="right" if c != columns[0] else "left")
    for r in rows:
        table.add_row(*[escape(_fmt(v)) for v in r])
    out.print(table)
    if csv_path is not None:
        Path(csv_path).parent.mkdir(parents=True, exist_ok=True)
        with open(csv_path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(columns)
            w.writerows(rows)
    if markdown_path is not None:
        lines = ["| " + " | ".join(map(str, columns)) + " |", "|" + "---|" * len(columns)]
        lines += ["| " + " | ".join(_fmt(v) for v in r) + " |" for r in rows]
        Path(markdown_path).write_text(f"### {title}\n\n" + "\n".join(lines) + "\n")


#: the layouts of `print_metric_table`, widest first
FULL, COMPACT, BLOCKS = "full", "compact", "blocks"
_MEASURE_WIDTH = 100_000   # wide enough that rich measures a table's natural (unwrapped) width


def print_metric_table(table: MetricTable, *, full_table: str | Path | None = None,
                       console: Console | None = None) -> str:
    """Print one of the paper's tables (eval, ablate, pipeline) and its note, fitted to the console's width.

    The widest layout that fits the width is printed, so no row label is ever cut and each row keeps one
    line (the blocks excepted):
      full     every value with its interval (and seed spread), as table.md has it;
      compact  the values alone, then a line naming `full_table` (the .md written) for the intervals;
      blocks   one block per row: its labels, then 'NC 98.7 [98.5, 98.9]' items wrapped to the width.
    The width is the console's: rich honours COLUMNS, and piped output (CI, log files) is 80 columns. The
    files written (`pipelines.evaluate.tables.write_table`) always keep the full layout.

    Args:
        full_table: the table's Markdown file, named when the intervals are left out.
        console: where to print [stdout's console].
    Returns:
        the layout printed: "full", "compact" or "blocks".
    """
    console = out if console is None else console
    layout = metric_table_layout(table, console.width, console)
    if layout == BLOCKS:
        console.print(Text(table.title, style="italic"), soft_wrap=False)
        for line in table_blocks(table, console.width):
            console.print(Text(line, style="" if line.startswith(" ") else "bold"), soft_wrap=True)
    else:
        console.print(_rich_metric_table(table, layout))
    console.print(Text(table_note(table)), soft_wrap=False)
    if layout == COMPACT:
        left_out = (f"Intervals{' and seed spreads' if _seeds(table) else ''} left out to fit {console.width} "
                    f"columns{'; the full table:' if full_table is not None else '.'}")
        if full_table is not None and len(f"{left_out} {full_table}") <= console.width:
            console.print(Text(f"{left_out} {full_table}"), soft_wrap=True)
        else:
            console.print(Text(left_out), soft_wrap=False)
            if full_table is not None:   # a path on a line of its own, never broken
                console.print(Text(str(full_table)), soft_wrap=True)
    return layout


def metric_table_layout(table: MetricTable, width: int, console: Console | None = None) -> str:
    """The widest layout of `print_metric_table` whose table is at most `width` columns wide."""
    console = out if console is None else console
    options = console.options.update_width(_MEASURE_WIDTH)
    for layout in (FULL, COMPACT):
        if console.measure(_rich_metric_table(table, layout), options=options).maximum <= width:
            return layout
    return BLOCKS


def _seeds(table: MetricTable) -> bool:
    return any(c.n_seeds > 1 for r in table.rows for c in r.cells)


def _rich_metric_table(table: MetricTable, layout: str) -> Table:
    """The full (two spaces between columns) or compact (one space; two after the labels) rich table."""
    full = layout == FULL
    n_labels = len(table.label_columns)
    rt = Table(title=escape(table.title), box=box.SIMPLE_HEAD, show_edge=False, pad_edge=False,
               padding=(0, 1 if full else 0, 0, 0))
    for c in table.label_columns:
        rt.add_column(escape(c), justify="left", no_wrap=True, overflow="fold")
    for c in table.value_columns:
        rt.add_column(escape(c), justify="right", no_wrap=True, overflow="fold")
    for row in display_rows(table, intervals=full):
        labels = row[:n_labels]
        if not full:
            labels[-1] += " "
        rt.add_row(*[escape(v) for v in labels + row[n_labels:]])
    return rt


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def print_failures(failures: Sequence[Any], path: str | Path | None) -> None:
    """Summarise recorded failures on stderr (never silently)."""
    if not failures:
        return
    where = f" (details in {escape(str(path))})" if path is not None and Path(path).exists() else ""
    err.print(f"[yellow]{len(failures)} input(s) failed[/]{where}:", highlight=False)
    for f in failures[:10]:
        err.print(f"  {escape(f.item)}: {f.error_type}: {escape(f.reason)}", highlight=False)
    if len(failures) > 10:
        err.print(f"  ... and {len(failures) - 10} more")
