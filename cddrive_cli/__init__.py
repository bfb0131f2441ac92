"""cddrive's command line: thin Typer commands over the pipelines and vocab libraries."""
from __future__ import annotations

import os
import signal
import sys


def _exit_while_starting(signum, frame):  # noqa: ARG001
    os.write(2, f"interrupted ({signal.Signals(signum).name}) while starting: nothing was done\n".encode())
    os._exit(130)


# The `cddrive` console script takes seconds to import (torch, ...): a SIGINT or SIGTERM in that time exits 130 at
# once, without a traceback; each command's own handlers (console.handle_errors) take over once it runs. Only for
# the console script, not for programs that import this package. A SIGINT inherited as ignored stays ignored.
if os.path.basename(sys.argv[0] if sys.argv else "") == "cddrive":
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _exit_while_starting)
    if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        signal.signal(signal.SIGTERM, _exit_while_starting)
