"""Exit codes of the infrastructure's failures (issue 30): a lost worker is never "bad input" (2) nor a failure
budget overrun (3), but exit 4, the headline naming the loss; bad input keeps 2 and 3."""
from __future__ import annotations

import pytest
import typer

from cddrive_cli.console import (EXIT_BAD_INPUT, EXIT_FAILURES, EXIT_INFRASTRUCTURE, exit_on_failures,
                                 handle_errors)
from pipelines.core.errors import DataFormatError, WorkerLostError
from pipelines.core.failures import Failure, FailureBudget


def _exit_code(fn) -> int:
    with pytest.raises(typer.Exit) as info:
        fn()
    return info.value.exit_code


def test_handle_errors_exits_4_for_the_infrastructure_and_2_for_bad_input(capsys):
    @handle_errors
    def lost():
        raise WorkerLostError("WorkerCrashedError: the Ray worker running this task died", fix="rerun")

    @handle_errors
    def bad():
        raise DataFormatError("log a: truncated pickle")

    assert _exit_code(lost) == EXIT_INFRASTRUCTURE == 4
    headline = "error: WorkerLostError: WorkerCrashedError: the Ray worker running this task died"
    assert headline in capsys.readouterr().err
    assert _exit_code(bad) == EXIT_BAD_INPUT


def test_lost_items_exit_4_whatever_the_failure_budget(capsys):
    lost = Failure("metric-cache", "log_a", "WorkerLostError", "WorkerCrashedError: the Ray worker died")
    bad = Failure("metric-cache", "log_b", "DataFormatError", "truncated")
    # within --max-failures 10, a lost item still exits 4: a rerun does it, the budget is for bad input
    assert _exit_code(lambda: exit_on_failures(2, 100, FailureBudget(count=10), failures=[bad, lost])) == 4
    text = " ".join(capsys.readouterr().err.split())
    assert "1 item(s) (100 scenes attempted) were lost to the infrastructure, not their input" in text
    assert "WorkerLostError: WorkerCrashedError: the Ray worker died" in text and "rerun" in text
    # bad input alone: the budget rules as before
    exit_on_failures(1, 100, FailureBudget(count=10), failures=[bad])
    assert _exit_code(lambda: exit_on_failures(1, 100, FailureBudget(), failures=[bad])) == EXIT_FAILURES
