"""Training data: sources, pair lists, image checks, planned batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from xdg_filter.errors import ImageError
from xdg_filter.evaluate import EvaluationError
from xdg_filter.train.data import (
    PairSource,
    PlannedBatches,
    check_images,
    load_pair,
    read_sources,
    resize_to,
)
from xdg_filter.train.recipe import PlannedBatch


def test_source_spec_splits_at_the_last_colon():
    source = PairSource.parse("C:/data/images:lists/pairs.npy")
    assert (str(source.images_root), str(source.pairs)) == ("C:/data/images", "lists/pairs.npy")
    with pytest.raises(EvaluationError, match="ROOT:LIST"):
        PairSource.parse("pairs.txt")


def test_text_and_npy_sources_combine_in_order_with_extra_npy_columns_ignored(demo_pairs, tmp_path):
    rows = demo_pairs.rows[:3]
    # A Doppelgangers-style object array: [img0, img1, label, n_inliers, pair_id].
    table = np.array([[a, b, label, 120, 7] for a, b, label in rows], dtype=object)
    np.save(tmp_path / "pairs.npy", table, allow_pickle=True)
    pairs = read_sources(
        [
            PairSource(demo_pairs.root, demo_pairs.pairs_txt),
            PairSource(demo_pairs.root, tmp_path / "pairs.npy"),
        ]
    )
    assert len(pairs) == len(demo_pairs.rows) + 3
    tail = [(p.image1.name, p.image2.name, p.label) for p in pairs[-3:]]
    assert tail == rows
    assert all(p.image1.parent == demo_pairs.root for p in pairs)


def test_unreadable_images_are_all_reported_before_training(demo_pairs, tmp_path):
    (tmp_path / "broken.png").write_bytes(b"not a png")
    listing = tmp_path / "pairs.txt"
    good = sorted(p.name for p in demo_pairs.root.iterdir())
    listing.write_text(
        f"{demo_pairs.root}/{good[0]} {tmp_path}/broken.png 1\n"
        f"{demo_pairs.root}/{good[1]} {tmp_path}/missing.png 0\n"
        f"{demo_pairs.root}/{good[0]} {demo_pairs.root}/{good[1]} 1\n"
    )
    pairs = read_sources([PairSource(tmp_path, listing)])
    with pytest.raises(ImageError) as err:
        check_images(pairs)
    message = str(err.value)
    assert "2 of 4" in message
    assert "broken.png" in message and "missing.png" in message
    assert f"{listing}:1" in message and f"{listing}:2" in message


def test_an_image_failing_mid_run_is_an_error_not_another_pair(demo_pairs, tmp_path):
    pairs = read_sources([PairSource(demo_pairs.root, demo_pairs.pairs_txt)])
    batches = PlannedBatches(pairs, [PlannedBatch((0, 1), (28, 28), (False, False))])
    moved = tmp_path / "moved.png"
    pairs[1].image2.rename(moved)
    try:
        with pytest.raises(ImageError, match="image not found"):
            batches[0]
    finally:
        moved.rename(pairs[1].image2)


def test_planned_batch_swaps_exactly_the_flipped_pairs(demo_pairs):
    pairs = read_sources([PairSource(demo_pairs.root, demo_pairs.pairs_txt)])
    images, labels = PlannedBatches(pairs, [PlannedBatch((2, 5), (42, 56), (True, False))])[0]
    assert images.shape == (2, 2, 3, 42, 56) and images.dtype == torch.uint8
    assert labels.tolist() == [pairs[2].label, pairs[5].label]
    assert torch.equal(images[0], load_pair(pairs[2], (42, 56)).flip(dims=[0]))
    assert torch.equal(images[1], load_pair(pairs[5], (42, 56)))


def test_resize_to_a_square_is_the_scorer_preprocessing():
    from xdg_filter.model.preprocess import resize_to_square

    image = np.random.default_rng(0).integers(0, 256, (30, 50, 3), dtype=np.uint8)
    assert np.array_equal(resize_to(image, 28, 28), resize_to_square(image, 28))
    assert resize_to(image, 28, 42).shape == (28, 42, 3)
