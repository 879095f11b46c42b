"""The reference 'resize' preprocessing, against an independent step-by-step computation."""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import torch
from PIL import Image, ImageOps

from xdg_filter.errors import ImageError
from xdg_filter.model.preprocess import (
    check_resolution,
    load_image,
    pil_resize,
    read_rgb,
    resize_to_square,
    to_tensor,
)

R = 112


def save(path, width: int, height: int, mode="RGB", seed=0, **kwargs):
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    # Smooth structure plus noise, so resampling filters differ visibly.
    pixels[..., 0] = np.linspace(0, 255, width, dtype=np.uint8)[None, :]
    Image.fromarray(pixels).convert(mode).save(path, **kwargs)
    return path


def by_hand(path, size: int) -> np.ndarray:
    """The addendum's steps, written out with PIL calls only."""
    image = ImageOps.exif_transpose(Image.open(path)).convert("RGB")
    w, h = image.size
    s = size / max(h, w)
    first = (int(round(w * s)), int(round(h * s)))
    if first != (w, h):
        shrink = first[0] < w or first[1] < h
        image = image.resize(first, Image.LANCZOS if shrink else Image.BICUBIC)
    if image.size != (size, size):
        shrink = size < image.size[0] or size < image.size[1]
        image = image.resize((size, size), Image.LANCZOS if shrink else Image.BICUBIC)
    return np.asarray(image)


@pytest.mark.parametrize(
    ("width", "height"),
    [(160, 120), (120, 160), (333, 101), (40, 30), (30, 70), (R, R), (R, 50)],
    ids=["4:3", "3:4", "wide", "upscaled", "upscaled-tall", "exact", "short-side-only"],
)
def test_resize_matches_the_reference_steps(tmp_path, width, height):
    path = save(tmp_path / "image.png", width, height)
    out = load_image(path, R)
    assert out.shape == (R, R, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, by_hand(path, R))


def test_a_4_3_photo_shrinks_with_lanczos_then_stretches_with_bicubic(tmp_path):
    path = save(tmp_path / "image.png", 160, 120)
    image = Image.open(path).convert("RGB")
    first = image.resize((112, 84), Image.LANCZOS)
    expected = np.asarray(first.resize((112, 112), Image.BICUBIC))
    np.testing.assert_array_equal(load_image(path, 112), expected)
    wrong_filter = np.asarray(image.resize((112, 84), Image.BICUBIC).resize((112, 112)))
    assert not np.array_equal(load_image(path, 112), wrong_filter)


def test_an_image_already_at_the_size_is_not_resampled(tmp_path):
    path = save(tmp_path / "image.png", R, R)
    np.testing.assert_array_equal(load_image(path, R), np.asarray(Image.open(path)))


def test_exif_orientation_is_applied(tmp_path):
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    path = save(tmp_path / "photo.jpg", 160, 120, exif=exif.tobytes())
    assert read_rgb(path).shape == (160, 120, 3)  # displayed upright: now taller than wide


@pytest.mark.parametrize("mode", ["L", "RGBA", "P"])
def test_grey_alpha_and_palette_images_become_rgb(tmp_path, mode):
    path = save(tmp_path / "image.png", 60, 40, mode=mode)
    assert read_rgb(path).shape == (40, 60, 3)


def test_a_16_bit_grey_png_is_scaled_to_8_bits_as_colmap_reads_it_not_clipped(tmp_path):
    """PIL's convert("RGB") (the reference's) clips a 16-bit grey PNG to white above 255;
    read_rgb scales it to 8 bits as OpenCV (and COLMAP) read it."""
    ramp = np.linspace(0, 65535, 40 * 60).reshape(40, 60).astype(np.uint16)
    path = tmp_path / "grey16.png"
    assert cv2.imwrite(str(path), ramp)
    with Image.open(path) as image:
        assert image.mode.startswith("I")  # PIL opens it as 16-bit grey
    rgb = read_rgb(path)
    assert rgb.shape == (40, 60, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb[:, :, 0], (ramp >> 8).astype(np.uint8))
    assert np.array_equal(rgb, cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
    assert 100 < rgb.mean() < 155  # a ramp, not white


def test_a_missing_image_is_an_error_naming_it(tmp_path):
    with pytest.raises(ImageError, match="not found: .*absent.jpg"):
        load_image(tmp_path / "absent.jpg")


@pytest.mark.parametrize(
    "kind, message",
    [("folder", "image is a folder"), ("fifo", "image is not a regular file \\(a pipe")],
)
def test_a_folder_or_a_pipe_named_as_an_image_says_what_it_is(tmp_path, kind, message):
    """Not "image not found" for something that is there; and a pipe is never opened (a
    reader would block until a writer came)."""
    from xdg_filter.engine.score_store import file_fingerprint

    path = tmp_path / "IMG_0001.jpg"
    if kind == "folder":
        path.mkdir()
    else:
        os.mkfifo(path)
    for read in (load_image, file_fingerprint):
        with pytest.raises(ImageError, match=f"{message}.*: .*IMG_0001.jpg"):
            read(path)


def test_a_name_too_long_for_the_file_system_is_an_image_not_found(tmp_path):
    """``Path.is_file`` raises for a name past the file system's limit (ENAMETOOLONG) instead
    of answering False: the image is "not found", an ImageError, not an OSError traceback."""
    path = tmp_path / ("x" * 300 + ".jpg")
    with pytest.raises(OSError):
        path.is_file()
    with pytest.raises(ImageError, match="image not found: .*xxx.jpg"):
        load_image(path)


def test_an_unreadable_image_is_an_error_naming_it(tmp_path):
    path = tmp_path / "broken.jpg"
    path.write_bytes(b"\xff\xd8 this is not really a jpeg")
    with pytest.raises(ImageError, match="cannot read image .*broken.jpg"):
        load_image(path)


def test_gif_images_are_refused_as_in_the_reference(tmp_path):
    path = save(tmp_path / "anim.gif", 30, 20, mode="P")
    with pytest.raises(ImageError, match="GIF"):
        load_image(path)


@pytest.mark.parametrize("resolution", [14, 112, 126, 560])
def test_multiples_of_the_patch_size_are_accepted(resolution):
    assert check_resolution(resolution) == resolution


@pytest.mark.parametrize("resolution", [0, -14, 100, 561, 112.0, "560"])
def test_other_resolutions_are_refused_clearly(resolution):
    with pytest.raises(ValueError, match="multiple of 14|integer"):
        check_resolution(resolution)


def test_the_suggestion_names_the_neighbouring_multiples():
    with pytest.raises(ValueError, match="try 98 or 112"):
        check_resolution(100)


def test_the_tensor_is_channels_first_in_unit_range():
    image = np.arange(2 * 2 * 3, dtype=np.uint8).reshape(2, 2, 3) * 20
    tensor = to_tensor(image)
    assert tensor.shape == (3, 2, 2) and tensor.dtype == torch.float32
    expected = torch.tensor(image[0, 1, 1] / 255, dtype=torch.float32)
    torch.testing.assert_close(tensor[1, 0, 1], expected)


def test_a_strip_far_wider_than_tall_is_resized_not_refused():
    """A 20000 x 3 strip scaled to a 504-pixel long edge rounds its short side to 0 pixels,
    which PIL refuses (a ValueError traceback in the XDG scorer and in training); it is 1."""
    strip = np.full((3, 20000, 3), 128, dtype=np.uint8)
    assert resize_to_square(strip, 504).shape == (504, 504, 3)
    assert pil_resize(strip, (504, 0)).shape == (1, 504, 3)
