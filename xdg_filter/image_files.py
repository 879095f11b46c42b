"""Image files through OpenCV's codecs, with Python doing the file I/O.

``cv2.imread`` and ``cv2.imwrite`` take a path as a C string. A path that is not valid UTF-8
(a photo folder copied from an old camera or another locale, which Python holds with surrogate
escapes) crashed the process with a segmentation fault inside OpenCV: the HTML report's
thumbnails, a report folder, the demo's folder, an evaluation plot. Here the bytes are read
and written by Python (any name the file system holds) and only decoded and encoded by
OpenCV, with the same flags and parameters.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def not_a_file(path: str | Path) -> str | None:
    """Why ``path`` cannot be read as an image file, in a few words ("not found", "is a
    folder", "is not a regular file (a pipe, device or socket)"), or None when it is one (a
    link to one too). A pipe would block the reader; a folder said "not found" before."""
    path = Path(path)
    try:
        if path.is_file():
            return None
        if path.is_dir():
            return "is a folder"
        if path.exists():
            return "is not a regular file (a pipe, device or socket)"
    except OSError:  # a name too long for the file system, a loop of links
        pass
    return "not found"


def read_image(path: str | Path, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """As ``cv2.imread(path, flags)``: the decoded image, or None when the file cannot be read
    (a file larger than the memory too) or decoded."""
    try:
        data = np.fromfile(Path(path), dtype=np.uint8)
    except (OSError, ValueError, MemoryError):  # MemoryError: a file larger than the memory
        return None
    if data.size == 0:
        return None
    try:
        return cv2.imdecode(data, flags)
    except cv2.error:
        return None


def write_image(path: str | Path, image: np.ndarray, params: tuple | list = ()) -> bool:
    """As ``cv2.imwrite(path, image, params)``: the format from the file's extension; False
    when OpenCV has no encoder for it or cannot encode the image. The file is written in one
    piece (an ``OSError`` from the file system propagates, as from ``open``)."""
    try:
        ok, encoded = cv2.imencode(Path(path).suffix, image, list(params))
    except cv2.error:
        return False
    if not ok:
        return False
    Path(path).write_bytes(encoded.tobytes())
    return True
