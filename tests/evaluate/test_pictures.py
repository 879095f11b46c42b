"""The match-graph and pair-evaluation pictures: written, readable, deterministic."""

import cv2
import numpy as np
import pytest

from xdg_filter.evaluate import EvaluationError, draw_match_graph, draw_pair_evaluation


def two_rings_with_doppelganger_pairs():
    """Images 1-8 and 11-18 in two rings, joined by three removed (doppelganger) pairs."""
    ring = lambda start: [(start + k, start + (k + 1) % 8) for k in range(8)]  # noqa: E731
    images = list(range(1, 9)) + list(range(11, 19))
    kept = ring(1) + ring(11)
    removed = [(1, 11), (3, 13), (5, 15)]
    return images, kept, removed


def red_pixels(image):
    b, g, r = (image[..., c].astype(int) for c in range(3))
    return int(np.sum((r > 180) & (g < 90) & (b < 90)))


def test_the_match_graph_png_is_written_and_reads_back(tmp_path):
    images, kept, removed = two_rings_with_doppelganger_pairs()
    path = tmp_path / "graph.png"
    drawn = draw_match_graph(images, kept, removed, path, size=(800, 600))
    read = cv2.imread(str(path))
    assert read.shape == (600, 800, 3)
    np.testing.assert_array_equal(read, drawn)


def test_removed_pairs_are_drawn_red_and_only_then():
    images, kept, removed = two_rings_with_doppelganger_pairs()
    with_removed = draw_match_graph(images, kept, removed)
    without = draw_match_graph(images, kept + removed, [])
    assert red_pixels(with_removed) > 10 * max(red_pixels(without), 1)


def test_the_layout_is_deterministic():
    images, kept, removed = two_rings_with_doppelganger_pairs()
    names = {i: f"img{i:03d}.jpg" for i in images}
    first = draw_match_graph(images, kept, removed, names=names)
    np.testing.assert_array_equal(first, draw_match_graph(images, kept, removed, names=names))


def test_a_graph_pair_naming_an_unknown_image_is_an_error():
    with pytest.raises(EvaluationError, match="removed pair names image id 99"):
        draw_match_graph([1, 2], [(1, 2)], [(1, 99)])


def test_the_pair_evaluation_png_is_written_and_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 300)
    p_match = np.clip(rng.normal(0.3 + 0.4 * labels, 0.15), 0, 1)
    drawn = draw_pair_evaluation(labels, p_match, tmp_path / "pairs.png", tau=0.5)
    assert drawn.shape == (600, 1400, 3)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "pairs.png")), drawn)


def test_the_pair_evaluation_of_one_class_is_an_error_not_a_picture(tmp_path):
    with pytest.raises(EvaluationError, match="both labels"):
        draw_pair_evaluation([1, 1], [0.2, 0.9], tmp_path / "pairs.png")
    assert not (tmp_path / "pairs.png").exists()


def test_an_unwritable_picture_path_is_an_error(tmp_path):
    with pytest.raises(EvaluationError, match="could not write the picture"):
        draw_pair_evaluation([0, 1], [0.2, 0.9], tmp_path / "missing" / "pairs.png")
