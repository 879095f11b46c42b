"""pycolmap's wheel, loaded before zlib, makes every later deflate in the process abort
("free(): invalid pointer" in a PNG write, in gzip). Importing xdg_filter loads zlib before any
of its modules can import pycolmap, and warns a script that imported pycolmap first. In a
subprocess: the failure is an abort of the whole interpreter, not an exception."""

from __future__ import annotations

import subprocess
import sys

WRITE_PNG = (
    "import cv2, numpy as np, sys; "
    "assert cv2.imwrite(sys.argv[1], np.zeros((30, 40, 3), np.uint8)); print('ok')"
)


def python(code: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_xdg_filter_first_then_pycolmap_writes_png_without_a_warning(tmp_path):
    run = python(f"import xdg_filter, pycolmap; {WRITE_PNG}", str(tmp_path / "x.png"))
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.strip() == "ok"
    assert "RuntimeWarning" not in run.stderr
    assert (tmp_path / "x.png").stat().st_size > 0


def test_a_script_that_imported_pycolmap_first_is_warned():
    run = python("import pycolmap, xdg_filter")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "pycolmap was imported before zlib" in run.stderr
    assert "import xdg_filter (or zlib) before pycolmap" in run.stderr


def test_zlib_loaded_before_pycolmap_is_not_warned():
    run = python("import zlib, pycolmap, xdg_filter")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "RuntimeWarning" not in run.stderr


def test_importing_the_package_loads_nothing_heavy_and_its_names_load_on_use():
    """``import xdg_filter`` stays light (the console script catches a Ctrl-C while the command
    loads only after it); the public names still resolve, each on first use."""
    run = python(
        "import sys, xdg_filter; "
        "print(sorted(m for m in ('click', 'cv2', 'numpy', 'pycolmap', 'torch') "
        "if m in sys.modules)); "
        "from xdg_filter import FilterOptions, filter_database, make_scorer, undo; "
        "print(filter_database.__module__, 'torch' in sys.modules); "
        "print(set(xdg_filter.__all__) <= set(dir(xdg_filter)))"
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.split("\n")[:3] == ["[]", "xdg_filter.pipeline False", "True"]
