"""A child process that a folder's mode bits bind, also when the tests run as root (as in CI).

Root may write into any folder whatever its mode bits (CAP_DAC_OVERRIDE), so ``chmod a-w``
alone tests nothing there. Run as root, the child runs in a user namespace of its own
(``unshare --user``): the same uid on the files, none of root's capabilities over them, so
a folder at 0500 is read-only to it as it is to any ordinary user. Run as anyone else, the
child is an ordinary process already.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path


def _prefix() -> list[str]:
    if os.geteuid() != 0:
        return []
    unshare = shutil.which("unshare")
    return [unshare, "--user"] if unshare else []


def run_unprivileged(args, *, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python ARGS`` in a child that mode bits bind."""
    return subprocess.run(
        [*_prefix(), sys.executable, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def why_not_unprivileged(folder: Path) -> str | None:
    """Why no child here is bound by a read-only ``folder`` (root without a usable ``unshare``:
    some container sandboxes forbid user namespaces), or None when one is."""
    if os.geteuid() == 0 and not _prefix():
        return "running as root without unshare(1): root writes into read-only folders"
    probe = run_unprivileged(
        ["-c", f"import os, sys; sys.exit(0 if not os.access({str(folder)!r}, os.W_OK) else 3)"]
    )
    if probe.returncode == 0:
        return None
    return f"a child here may still write into a read-only folder ({probe.stderr.strip()[-200:]})"


def read_only_folder(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    path.chmod(0o500)
    return path
