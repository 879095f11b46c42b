"""The reference's 'resize' preprocessing (xtcpete/xdg ``src/utils/dataset.py``), exactly.

1. Read with PIL, apply the EXIF orientation, convert to RGB uint8 (OpenCV if PIL cannot read
   the file; GIFs are refused, as in the reference). One departure: a 16-bit greyscale image
   (a PNG or TIFF from a machine-vision camera) is scaled to 8 bits (value // 256, as COLMAP
   and OpenCV read it) where PIL's ``convert("RGB")``, the reference's, clips every value
   above 255 to white.
2. Resize, aspect kept, so the long edge is R: ``(round(w * s), round(h * s))``, ``s = R / max``.
3. Resize to exactly R x R: the aspect ratio is *not* kept (the model was trained on stretched
   images).

Both resizes use PIL, LANCZOS if either side shrinks, else BICUBIC, and none when the size is
unchanged; the image is uint8 between them. PIL is needed for parity: OpenCV's Lanczos and
bicubic kernels differ from PIL's antialiased ones. The model divides by 255 and applies the
ImageNet normalisation itself.
"""

from __future__ import annotations

import operator
from pathlib import Path

import cv2
import numpy as np
import torch
from PIL import Image, ImageOps

from xdg_filter.defaults import DEFAULT_RESOLUTION
from xdg_filter.errors import ImageError
from xdg_filter.image_files import not_a_file, read_image

PATCH_SIZE = 14


def check_resolution(resolution: int) -> int:
    """``resolution`` if it is a positive multiple of the 14-pixel patch, else a ValueError."""
    try:
        resolution = operator.index(resolution)
    except TypeError:
        raise ValueError(f"resolution must be an integer, not {resolution!r}") from None
    if resolution <= 0 or resolution % PATCH_SIZE:
        lower = max(PATCH_SIZE, resolution // PATCH_SIZE * PATCH_SIZE)
        raise ValueError(
            f"resolution {resolution!r} is not a positive multiple of {PATCH_SIZE} "
            f"(the DA3 patch size); try {lower} or {lower + PATCH_SIZE}"
        )
    return resolution


def read_rgb(path: str | Path) -> np.ndarray:
    """The image at ``path`` as (H, W, 3) uint8 RGB, EXIF orientation applied."""
    path = Path(path)
    if (why := not_a_file(path)) is not None:
        raise ImageError(f"image {why}: {path}")
    try:
        with Image.open(path) as image:
            if image.format == "GIF":
                raise ImageError(f"GIF images are not supported: {path}")
            upright = ImageOps.exif_transpose(image)
            if upright.mode.startswith("I;16") or upright.mode == "I":
                return sixteen_bit_grey_to_rgb(np.asarray(upright))
            return np.array(upright.convert("RGB"))
    except ImageError:
        raise
    except Exception as pil_error:  # PIL cannot decode it: try OpenCV, as the reference does
        bgr = read_image(path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ImageError(f"cannot read image {path}: {pil_error}") from None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def sixteen_bit_grey_to_rgb(grey: np.ndarray) -> np.ndarray:
    """(H, W) 16-bit values (PIL's "I;16" or "I" modes) -> (H, W, 3) uint8: value // 256, as
    COLMAP and OpenCV read them (PIL's own conversion clips them at 255)."""
    eight = (np.clip(grey.astype(np.int64), 0, 65535) >> 8).astype(np.uint8)
    return np.repeat(eight[:, :, None], 3, axis=2)


def pil_resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) -> (size[1], size[0], 3) uint8; ``size`` is (width, height) as in PIL."""
    image = np.clip(image, 0, 255).astype(np.uint8)
    height, width = image.shape[:2]
    # A side rounded to 0 (a 20000 x 3 panorama strip scaled to the long edge) is 1 pixel.
    size = (max(1, int(size[0])), max(1, int(size[1])))
    if size == (width, height):
        return image
    shrinks = size[0] < width or size[1] < height
    resample = Image.Resampling.LANCZOS if shrinks else Image.Resampling.BICUBIC
    return np.array(Image.fromarray(image).resize(size, resample=resample))


def resize_to_square(image: np.ndarray, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """(H, W, 3) uint8 -> (R, R, 3) uint8: long edge to R (aspect kept), then stretched to R x R."""
    height, width = image.shape[:2]
    scale = resolution / max(height, width)
    long_edge = pil_resize(image, (int(round(width * scale)), int(round(height * scale))))
    return pil_resize(long_edge, (resolution, resolution))


def load_image(path: str | Path, resolution: int = DEFAULT_RESOLUTION) -> np.ndarray:
    """The model's view of one image: (R, R, 3) uint8 RGB."""
    return resize_to_square(read_rgb(path), check_resolution(resolution))


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(R, R, 3) uint8 -> (3, R, R) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255
