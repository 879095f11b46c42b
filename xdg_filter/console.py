"""The console script's first step: an interrupt while the tool is still loading.

Loading the command (click, numpy, pycolmap, sqlite, the scorers; torch when asked for) takes
seconds on a small machine. A Ctrl-C in that window raised KeyboardInterrupt inside an import
and printed a traceback; here it exits with the interrupt's status (130) and one line, since
nothing has been read or written yet. This module imports nothing heavy itself, and neither
does the package's ``__init__`` (its public names load on first use).

SIGTERM (``timeout``, a scheduler's cancel) is handled as a Ctrl-C once the command runs
(:func:`xdg_filter.cli.run_cli`). In the loading window it killed the process by the signal
(status 143 from a shell), or, once pycolmap's import had installed its logging library's
handler, printed a C++ stack dump first. So SIGTERM is blocked while loading and delivered
(as a Ctrl-C) once the handler is in place: the same one line and 130, at most the rest of
the loading later.
"""

from __future__ import annotations

import signal
import sys

from xdg_filter.errors import ExitCode
from xdg_filter.faults import pause_point

# Not on every platform (Windows has no signal masks); there SIGTERM keeps its default.
CAN_BLOCK = hasattr(signal, "pthread_sigmask")


def main() -> None:
    """``xdg-filter`` and ``python -m xdg_filter``."""
    try:
        if CAN_BLOCK:
            signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        try:
            pause_point("loading")  # a test interrupts the process standing here
            from xdg_filter.cli import run_cli, terminate_as_interrupt

            terminate_as_interrupt()  # after pycolmap's import, which set its own handler
        finally:
            if CAN_BLOCK:  # a SIGTERM that came while loading raises KeyboardInterrupt here
                signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    except KeyboardInterrupt:
        message = "xdg-filter: interrupted while starting; nothing was read or written"
        print(message, file=sys.stderr)
        sys.exit(ExitCode.INTERRUPTED)
    run_cli()
