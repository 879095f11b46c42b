"""Run the real CLI: in-process through click, or as a separate process."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from click.testing import CliRunner

from xdg_filter.cli import main


def xdg(*args, input=None):
    """Invoke ``xdg-filter ARGS`` in-process; returns click's Result (stdout/stderr apart)."""
    return CliRunner().invoke(main, [str(a) for a in args], input=input, catch_exceptions=False)


def xdg_json(*args) -> tuple[int, dict]:
    result = xdg(*args, "--json")
    return result.exit_code, (json.loads(result.stdout) if result.stdout.strip() else {})


def xdg_process(*args, env=None, timeout=120) -> subprocess.CompletedProcess:
    """``python -m xdg_filter ARGS`` in a child process (for kills, locks and real exit codes)."""
    return subprocess.run(
        [sys.executable, "-m", "xdg_filter", *map(str, args)],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        timeout=timeout,
    )
