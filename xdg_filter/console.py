"""The console script's first step: a Ctrl-C while the tool is still loading.

Loading the command (click, numpy, pycolmap, sqlite, the scorers; torch when asked for) takes
seconds on a small machine. A Ctrl-C in that window raised KeyboardInterrupt inside an import
and printed a traceback; here it exits with the interrupt's status (130) and one line, since
nothing has been read or written yet. This module imports nothing heavy itself, and neither
does the package's ``__init__`` (its public names load on first use).
"""

from __future__ import annotations

import sys

from xdg_filter.errors import ExitCode
from xdg_filter.faults import pause_point


def main() -> None:
    """``xdg-filter`` and ``python -m xdg_filter``."""
    try:
        pause_point("loading")  # a test interrupts the process standing here
        from xdg_filter.cli import run_cli
    except KeyboardInterrupt:
        message = "xdg-filter: interrupted while starting; nothing was read or written"
        print(message, file=sys.stderr)
        sys.exit(ExitCode.INTERRUPTED)
    run_cli()
