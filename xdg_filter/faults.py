"""Fault injection for the tests that prove crash safety: a real ``kill -9`` at a named point.

Only tests set ``XDG_FILTER_FAULT=<point>`` (and, under torchrun, ``XDG_FILTER_FAULT_RANK=<rank>``
to kill one worker only). Unset, a fault point costs one dictionary lookup. It ships in the
package because the points sit in the edit's own code path, which the tests must run as is.
"""

from __future__ import annotations

import os
import signal
import time


def fault_point(name: str) -> None:
    """SIGKILL this process at ``name`` when the environment asks for it."""
    if os.environ.get("XDG_FILTER_FAULT") != name:
        return
    rank = os.environ.get("XDG_FILTER_FAULT_RANK")
    if rank is None or rank == os.environ.get("RANK", "0"):
        os.kill(os.getpid(), signal.SIGKILL)


def pause_point(name: str) -> None:
    """Sleep at ``name`` when ``XDG_FILTER_PAUSE=<name>[:seconds]`` (default 3 s), so that a
    test can interrupt, or race another process against, a run standing exactly there."""
    wanted, _, seconds = os.environ.get("XDG_FILTER_PAUSE", "").partition(":")
    if wanted == name:
        time.sleep(float(seconds or 3.0))
