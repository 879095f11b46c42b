"""The report's pictures: thumbnails, a pair with its inliers drawn, a model seen from above.

OpenCV only. Thumbnails are cached by image content (BLAKE2b of the file, the score store's
fingerprint), so an image shared by a hundred pairs is decoded once, and writing the report
again over the same folder decodes nothing.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from xdg_filter.image_files import not_a_file, read_image, write_image

THUMB_EDGE = 640  # longest edge of a thumbnail, pixels
PAIR_HEIGHT = 340  # height of each half of a pair picture
MAX_LINES = 150  # inlier matches drawn per pair (evenly spaced over the stored order)
JPEG_QUALITY = 82
MISSING = (205, 205, 205)


@dataclass(frozen=True)
class Thumbnail:
    file: str | None  # path relative to the report folder; None when there is no picture
    problem: str | None = None  # why there is no picture


class Thumbnails:
    """Thumbnails of the database's images in ``folder`` (``<fingerprint>.jpg``).

    :meth:`prepare` makes the missing ones (in threads: OpenCV releases the GIL) and
    :meth:`image` reads one back; only the last ``keep`` decoded thumbnails stay in memory.
    """

    def __init__(self, images: Path | None, folder: Path, keep: int = 128):
        self.images, self.folder, self.keep = images, folder, keep
        self._by_name: dict[str, Thumbnail] = {}
        self._decoded: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()
        self.made = self.reused = 0

    def prepare(self, names, pool: ThreadPoolExecutor) -> None:
        todo = sorted(set(names) - set(self._by_name))
        for name, thumb in zip(todo, pool.map(self._make, todo), strict=True):
            self._by_name[name] = thumb

    def __getitem__(self, name: str) -> Thumbnail:
        if name not in self._by_name:
            self._by_name[name] = self._make(name)
        return self._by_name[name]

    def image(self, name: str) -> np.ndarray | None:
        thumb = self[name]
        if thumb.file is None:
            return None
        with self._lock:
            if name in self._decoded:
                return self._decoded[name]
        image = read_image(self.folder.parent / thumb.file, cv2.IMREAD_COLOR)
        with self._lock:
            if len(self._decoded) >= self.keep:
                self._decoded.pop(next(iter(self._decoded)))
            self._decoded[name] = image
        return image

    def _make(self, name: str) -> Thumbnail:
        from xdg_filter.engine.score_store import file_fingerprint

        if self.images is None:
            return Thumbnail(None, "no --images folder given")
        path = self.images / name
        if (why := not_a_file(path)) is not None:
            return Thumbnail(None, f"{path} {why}")
        try:
            target = self.folder / f"{file_fingerprint(path)}.jpg"
        except OSError as err:  # unreadable (permissions, an I/O error): an input's problem
            return Thumbnail(None, f"{path} cannot be read ({err.strerror or err})")
        relative = f"{self.folder.name}/{target.name}"
        if target.is_file():
            with self._lock:
                self.reused += 1
            return Thumbnail(relative)
        image = _decode_at_least(path, THUMB_EDGE)
        if image is None:
            return Thumbnail(None, f"{path} cannot be decoded")
        scale = THUMB_EDGE / max(image.shape[:2])
        if scale < 1:
            size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        self.folder.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(f"{target.stem}.{threading.get_ident()}.part.jpg")
        try:
            write_jpeg(partial, image)
            partial.replace(target)  # a killed run leaves no truncated thumbnail under its hash
        except BaseException:
            partial.unlink(missing_ok=True)  # a full disk: no half-written temporary either
            raise
        with self._lock:
            self.made += 1
        return Thumbnail(relative)


def _decode_at_least(path: Path, edge: int) -> np.ndarray | None:
    """The image, decoded at 1/2, 1/4 or 1/8 size when that still leaves ``edge`` pixels on
    its long side (JPEG decodes that much faster: a 4000-pixel photo 5-10x)."""
    # Keypoints are in the pixel frame COLMAP decoded, which ignores EXIF orientation.
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    try:
        with Image.open(path) as header:
            long_side = max(header.size)
    except Image.DecompressionBombError:
        long_side = 1 << 30  # past Pillow's pixel limit (a 20000 x 20000 PNG): the 1/8 decode
    except (OSError, ValueError):
        long_side = 0
    for factor, reduced in (
        (8, cv2.IMREAD_REDUCED_COLOR_8),
        (4, cv2.IMREAD_REDUCED_COLOR_4),
        (2, cv2.IMREAD_REDUCED_COLOR_2),
    ):
        if long_side // factor >= edge:
            flags = reduced | cv2.IMREAD_IGNORE_ORIENTATION
            break
    return read_image(path, flags)


def _panel(thumb: np.ndarray | None, size: tuple[int, int]) -> tuple[np.ndarray, float, float]:
    """The image scaled to PAIR_HEIGHT (or a grey stand-in of the camera's shape), and the
    factors from keypoint pixels (camera ``size``) to panel pixels."""
    width, height = size
    panel_width = max(1, round(width * PAIR_HEIGHT / height))
    if thumb is None:
        panel = np.full((PAIR_HEIGHT, panel_width, 3), MISSING, np.uint8)
        cv2.putText(panel, "no image", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (90, 90, 90), 1, 16)
    else:
        panel = cv2.resize(thumb, (panel_width, PAIR_HEIGHT), interpolation=cv2.INTER_AREA)
    return panel, panel_width / width, PAIR_HEIGHT / height


def _hue_colours(values: np.ndarray) -> np.ndarray:
    """BGR colours along the hue circle for values in [0, 1] (neighbours get near hues)."""
    hsv = np.stack(
        [
            (values * 150).astype(np.uint8),
            np.full(values.size, 230, np.uint8),
            np.full(values.size, 255, np.uint8),
        ],
        axis=1,
    )
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0].astype(int)


def draw_pair(
    thumb1: np.ndarray | None,
    thumb2: np.ndarray | None,
    size1: tuple[int, int],
    size2: tuple[int, int],
    keypoints1: np.ndarray,
    keypoints2: np.ndarray,
    matches: np.ndarray,
) -> np.ndarray:
    """The two images side by side with up to MAX_LINES verified inlier matches drawn.

    ``matches`` (M, 2) keypoint indices into ``keypoints1`` / ``keypoints2`` ((N, 2) pixels in
    the camera frames ``size1`` / ``size2``). Matches are coloured by their x in image 1, so a
    consistent mapping reads as an ordered fan and a mirrored one as crossing colours.
    """
    left, sx1, sy1 = _panel(thumb1, size1)
    right, sx2, sy2 = _panel(thumb2, size2)
    gap = 6
    canvas = np.full((PAIR_HEIGHT, left.shape[1] + gap + right.shape[1], 3), 255, np.uint8)
    canvas[:, : left.shape[1]] = left
    canvas[:, left.shape[1] + gap :] = right
    valid = (matches[:, 0] < len(keypoints1)) & (matches[:, 1] < len(keypoints2))
    matches = matches[valid]
    if len(matches) > MAX_LINES:
        matches = matches[np.linspace(0, len(matches) - 1, MAX_LINES).round().astype(int)]
    if len(matches):
        p1 = keypoints1[matches[:, 0]] * [sx1, sy1]
        p2 = keypoints2[matches[:, 1]] * [sx2, sy2] + [left.shape[1] + gap, 0]
        colours = _hue_colours(np.clip(p1[:, 0] / max(left.shape[1], 1), 0, 1))
        overlay = canvas.copy()
        for a, b, colour in zip(
            p1.round().astype(int), p2.round().astype(int), colours, strict=True
        ):
            colour = tuple(int(c) for c in colour)
            cv2.line(overlay, tuple(a), tuple(b), colour, 1, cv2.LINE_AA)
        canvas = cv2.addWeighted(overlay, 0.75, canvas, 0.25, 0)
        for a, b, colour in zip(
            p1.round().astype(int), p2.round().astype(int), colours, strict=True
        ):
            colour = tuple(int(c) for c in colour)
            cv2.circle(canvas, tuple(a), 3, colour, -1, cv2.LINE_AA)
            cv2.circle(canvas, tuple(b), 3, colour, -1, cv2.LINE_AA)
    return canvas


def write_jpeg(path: Path, image: np.ndarray) -> None:
    if not write_image(path, image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
        raise OSError(f"could not write {path}")


# --- a model from above ----------------------------------------------------------------------


@dataclass(frozen=True)
class ModelView:
    """What the top-down picture shows of one model."""

    names: list[str]
    centres: np.ndarray  # (C, 3)
    points: np.ndarray  # (P, 3)
    up: np.ndarray  # (3,) unit: minus the mean of the cameras' y axes (COLMAP's y is down)


def read_model(path: Path, max_points: int = 60000) -> ModelView:
    """Camera centres and (a deterministic sample of) the points of the model at ``path``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(path))
    names, centres, downs = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        names.append(image.name)
        centres.append(np.asarray(image.projection_center()))
        rotation = np.asarray(image.cam_from_world().rotation.matrix())
        downs.append(rotation[1])  # the camera's y axis in world coordinates
    points = np.zeros((0, 3))
    if max_points:
        points = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    if len(points) > max_points:
        points = points[np.linspace(0, len(points) - 1, max_points).astype(int)]
    up = -np.mean(downs, axis=0) if downs else np.array([0.0, 0.0, 1.0])
    up = up / max(np.linalg.norm(up), 1e-12)
    return ModelView(names, np.array(centres).reshape(-1, 3), points, up)


def top_down_axes(view: ModelView) -> np.ndarray:
    """(2, 3): the picture's x (right) and y (down) axes for a view from above.

    x follows the cameras' main direction of travel; y = x x up, so that the picture is the
    ground seen from above, not its mirror image.
    """
    up = view.up
    helper = np.eye(3)[np.argmin(np.abs(up))]
    first = np.cross(up, helper)
    first /= np.linalg.norm(first)
    if len(view.centres) >= 2:
        plane = np.stack([first, np.cross(up, first)])
        flat = (view.centres - view.centres.mean(axis=0)) @ plane.T
        _, _, vt = np.linalg.svd(flat, full_matrices=False)
        first = vt[0] @ plane
    return np.stack([first, np.cross(first, up)])


def draw_model_top_down(
    view: ModelView,
    order: dict[str, int],
    size: tuple[int, int] = (640, 480),
    title: str = "",
) -> np.ndarray:
    """Points grey, camera centres coloured by capture order (file name order), from above.

    A fold shows as colours of both ends of the capture lying on top of each other.
    """
    width, height = size
    canvas = np.full((height, width, 3), 255, np.uint8)
    axes = top_down_axes(view)
    cams = view.centres @ axes.T
    pts = view.points @ axes.T
    if len(pts):
        low = np.minimum(np.percentile(pts, 2, axis=0), cams.min(axis=0, initial=np.inf))
        high = np.maximum(np.percentile(pts, 98, axis=0), cams.max(axis=0, initial=-np.inf))
    elif len(cams):
        low, high = cams.min(axis=0), cams.max(axis=0)
    else:
        low, high = np.zeros(2), np.ones(2)
    margin, top = 20, 46
    span = np.maximum(high - low, 1e-9)
    scale = min((width - 2 * margin) / span[0], (height - top - margin) / span[1])
    offset = (
        np.array([margin, top])
        + (np.array([width - 2 * margin, height - top - margin]) - span * scale) / 2
    )

    def px(xy):
        return np.rint((xy - low) * scale + offset).astype(np.int32)

    if len(pts):
        p = px(pts)
        inside = (p[:, 0] >= 0) & (p[:, 0] < width) & (p[:, 1] >= 0) & (p[:, 1] < height)
        p = p[inside]
        canvas[p[:, 1], p[:, 0]] = (110, 110, 110)
        if len(p) < 20000:  # few points: 2 x 2 dots, or they vanish
            right, below = np.minimum(p + 1, [width - 1, height - 1]).T
            canvas[p[:, 1], right] = canvas[below, p[:, 0]] = canvas[below, right] = 110
    if len(cams):
        rank = np.array([order.get(n, 0) for n in view.names], np.float64)
        shade = ((rank - rank.min()) / max(np.ptp(rank), 1) * 255).astype(np.uint8)
        colours = cv2.applyColorMap(shade[:, None], cv2.COLORMAP_TURBO)[:, 0]
        c = px(cams)
        for k in np.argsort(rank):
            cv2.circle(
                canvas, tuple(int(v) for v in c[k]), 5, tuple(int(v) for v in colours[k]), -1, 16
            )
            cv2.circle(canvas, tuple(int(v) for v in c[k]), 5, (40, 40, 40), 1, 16)
    cv2.putText(canvas, title, (margin, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, 16)
    return canvas
