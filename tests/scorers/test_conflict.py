"""The conflict scorer, on real pycolmap databases and real rendered scenes (no mocks)."""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import tempfile

import numpy as np
import pycolmap
import pytest
from helpers.array_views import array_view
from helpers.examples import load_example
from helpers.synthetic import row_hashes

from xdg_filter.colmap.database import ColmapDatabase, pair_id_to_image_pair
from xdg_filter.scorers import ScorerOptions, make_scorer
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.conflict import (
    ConflictScorer,
    Split,
    breaks_left_warning,
    first_reconstruction,
    map_copy,
    maximum_spanning_tree,
    pairs_inside,
    rays_between,
    repairs,
    spectral_order,
    stretch_cut,
    tree_side,
)
from xdg_filter.scorers.consistency import transferred_shares
from xdg_filter.scorers.model_view import ModelView
from xdg_filter.scorers.splits import (
    candidate_sides,
    capture_order,
    capture_order_holds,
    capture_order_support,
    closes_loop,
    sequence_breaks,
    sequence_sides,
    tree_middle,
    unplaced_neighbours,
)


def _inputs(database, images=None) -> ScoringInputs:
    with ColmapDatabase.open(database, writable=False) as db:
        candidates = db.list_pairs(15).candidates
        names = db.image_names()
    return ScoringInputs(candidates, database, images, names)


def _all_inliers(database) -> dict:
    """Every verified pair's inlier matches, by pair id."""
    with ColmapDatabase.open(database, writable=False) as db:
        return {r.pair_id: r.inlier_matches for r in db.iter_two_view_geometries()}


def _two_cliques(size: int, weak: float):
    """Two cliques of ``size`` nodes, joined by one edge of weight ``weak``."""
    edges, weights = [], []
    for offset in (0, size):
        for a in range(size):
            for b in range(a + 1, size):
                edges.append((offset + a, offset + b))
                weights.append(10.0)
    edges.append((size - 1, size))
    weights.append(weak)
    return np.array(edges), np.array(weights)


def test_the_spanning_tree_keeps_the_heavy_edges_and_its_weak_edge_cuts_the_cliques_apart():
    edges, weights = _two_cliques(5, weak=0.5)
    tree = maximum_spanning_tree(10, edges, weights)
    assert len(tree) == 9
    bridge = int(np.flatnonzero(weights[tree] == 0.5)[0])
    side = tree_side(10, edges[tree], bridge)
    assert sorted(np.flatnonzero(side).tolist()) in ([0, 1, 2, 3, 4], [5, 6, 7, 8, 9])


def _ring_with_two_seams():
    """A ring of 16 views, neighbours joined by weight 10, except two seams of weight 2 at
    (3, 4) and (11, 12) and one weaker link of weight 1 at (0, 1) between them: the spanning
    tree drops the weak link, so neither seam's cut alone separates the half {4..11}."""
    edges = np.array([(k, (k + 1) % 16) for k in range(16)])
    weights = np.full(16, 10.0)
    weights[[3, 11]] = 2.0
    weights[0] = 1.0
    return edges, weights


def test_the_part_between_two_tree_edges_is_one_half_of_a_ring():
    edges, weights = _ring_with_two_seams()
    tree = maximum_spanning_tree(16, edges, weights)
    tree_edges = edges[tree]
    assert (0, 1) not in map(tuple, tree_edges.tolist())
    seam_a, seam_b = (int(np.flatnonzero((tree_edges == e).all(1))[0]) for e in ([3, 4], [11, 12]))
    half = set(range(4, 12))
    assert set(np.flatnonzero(tree_middle(16, tree_edges, seam_a, seam_b)).tolist()) == half
    # Neither seam alone gives that half (the tree runs 1 -> 15 -> 0).
    for seam in (seam_a, seam_b):
        side = set(np.flatnonzero(tree_side(16, tree_edges, seam)).tolist())
        assert side != half and set(range(16)) - side != half


def test_the_candidate_splits_hold_the_ring_half_once_and_no_split_twice():
    edges, weights = _ring_with_two_seams()
    sides = candidate_sides(16, edges, weights, max_splits=64, pair_cuts=8)
    keys = [frozenset(np.flatnonzero(s if s[0] else ~s).tolist()) for s in sides]
    assert len(keys) == len(set(keys))
    assert frozenset(set(range(16)) - set(range(4, 12))) in keys
    # Without the parts between two tree edges, only the sweep of the spectral order could
    # find it; the tree's own cuts cannot.
    tree_only = candidate_sides(16, edges, weights, max_splits=64, pair_cuts=0)
    assert len(tree_only) < len(sides)
    assert candidate_sides(3, np.zeros((0, 2), dtype=np.int64), np.zeros(0), 64, 8) == []


# The capture order is the natural order of the names; digit runs of any length and script
# compare by value (no int(): it refuses past 4,300 digits), and characters that look like
# digits but are not decimal (superscripts, circled numbers: str.isdigit() says yes, int()
# says no) compare as text.
CAPTURE_ORDERS = {
    "natural order": [
        "IMG_09.jpg",
        "IMG_9.jpg",
        "IMG_10.jpg",
        "IMG_100.jpg",
        "a/IMG_2.jpg",
        "b/IMG_1.jpg",
    ],
    "any name a database can hold": [
        "12",
        "img_\u0669",
        "img_\u0661\u0660",
        "p8",
        "p" + "7" * 5000,
        "x1\u00b2",
        "x1\u246000",
    ],
    "no names": [],
}


@pytest.mark.parametrize("case", sorted(CAPTURE_ORDERS))
def test_the_capture_order_is_the_natural_order_of_the_names(case):
    expected = CAPTURE_ORDERS[case]
    names = expected[::-2] + expected[-2::-2]  # the same names in another order
    order = capture_order(names)
    assert [names[k] for k in order] == expected
    assert sorted(order.tolist()) == list(range(len(names)))


def _ring_graph(n: int):
    """Every pair of ``n`` photos taken round a ring, in order: the two next to each other
    share 300 inliers, those two apart 150, any other two 20 (every pair verifies)."""
    edges, strength = [], []
    for a in range(n):
        for b in range(a + 1, n):
            step = min(b - a, n - (b - a))
            edges.append((a, b))
            strength.append({1: 300, 2: 150}.get(step, 20))
    return np.array(edges), np.array(strength)


def test_photos_named_in_the_order_they_were_taken_are_each_others_strong_pairs():
    """In capture order (names IMG_1 ... IMG_12, ``IMG_10`` after ``IMG_9``) every two photos
    next to each other are one of the two strongest pairs of each; the 12 ring pairs are the
    only such pairs of the 66, so chance gives 11 x 12/66 = 2 of the 11. Trusted."""
    edges, strength = _ring_graph(12)
    names = [f"IMG_{k + 1}" for k in range(12)]
    held, tested, chance = capture_order_support(names, edges, strength)
    assert (held, tested) == (11, 11) and chance == pytest.approx(12 / 66)
    assert capture_order_holds(held, tested, chance)


def test_photos_named_in_no_order_of_capture_are_not_trusted():
    """The same ring with each photo named by another place (node k named as place 5k mod
    12): no two photos next to each other by name are next to each other on the ring, or two
    apart. Not trusted. The strongest pairs of a photo count ties at the second count: with
    every pair at 20 inliers, every pair is a strong pair, and no order can tell."""
    edges, strength = _ring_graph(12)
    names = [f"IMG_{(5 * k) % 12 + 1:02d}" for k in range(12)]
    held, tested, chance = capture_order_support(names, edges, strength)
    assert (held, tested) == (0, 11)
    assert not capture_order_holds(held, tested, chance)
    flat = np.full(len(edges), 20)
    held, tested, chance = capture_order_support(names, edges, flat)
    assert (held, tested, chance) == (11, 11, 1.0)
    assert not capture_order_holds(held, tested, chance)


@pytest.mark.parametrize(
    "held, tested, chance, trusted",
    [
        (8, 10, 0.3, True),  # 8 against 3 by chance, 1.45 spread: 3.4 above it
        (7, 10, 0.3, False),  # a majority, but 2.8 spreads above chance
        (6, 10, 0.05, True),
        (5, 10, 0.05, False),  # half is no majority
        (3, 3, 1.0, False),  # every pair a strong pair: no order can tell
        (0, 0, 0.0, False),  # one photo
    ],
)
def test_an_order_is_trusted_by_a_majority_of_neighbours_well_above_chance(
    held, tested, chance, trusted
):
    assert capture_order_holds(held, tested, chance) is trusted


def test_photos_named_out_of_their_place_leave_their_neighbours_unplaced():
    """The ring named in order but for photos 3 and 9, whose names are swapped: every pair
    of neighbours by name with photo 3 or 9 in it, and every pair whose other photo has 3 or
    9 on its other side, is unplaced; the rest of the order, the ends and the ring's last and
    first photo are placed. In order, nothing is unplaced."""
    edges, strength = _ring_graph(12)
    assert unplaced_neighbours([f"IMG_{k:02d}" for k in range(12)], edges, strength) == set()
    place = list(range(12))
    place[3], place[9] = 9, 3
    names = [f"IMG_{place[k]:02d}" for k in range(12)]  # by name: 0 1 2 9 4 ... 8 3 10 11
    found = unplaced_neighbours(names, edges, strength)
    assert found == {(1, 2), (2, 9), (4, 9), (4, 5), (7, 8), (3, 8), (3, 10), (10, 11)}


def test_a_break_between_photos_named_out_of_their_place_is_none(turntable, turntable_known):
    """Steps 9 and 10 take a break only between two photos that their other neighbours by
    name place there (``ConflictScorer.placed``; session 29: with 30 % of the names
    shuffled, step 10 kept doppelganger pairs between photos named out of their place as
    breaks and folded duplicates 0 and 1). The turntable's model with photos 5-7 moved has
    two breaks, and step 10 maps the stretch between them; with one of them marked unplaced,
    step 9 names the other only (from which step 10 still finds the stretch); with both,
    neither step finds anything."""
    view, pairs, inliers, p, _, _ = _moved_stretch_state(turntable, turntable_known)
    scorer = ConflictScorer(repair_breaks=True)
    both = scorer.breaks_left([view], pairs, inliers)
    stretches = scorer.repair_stretches(view, pairs, inliers, p)
    assert len(both) == 2 and stretches
    row = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    ids = dict(zip(view.names, view.image_ids.tolist(), strict=True))
    gone = tuple(sorted((ids[both[0]["image1"]], ids[both[0]["image2"]])))
    scorer._unplaced = {gone}
    assert not scorer.placed(view, row[gone[0]], row[gone[1]])
    assert scorer.breaks_left([view], pairs, inliers) == both[1:]
    assert scorer.repair_stretches(view, pairs, inliers, p)
    scorer._unplaced |= {tuple(sorted((ids[both[1]["image1"]], ids[both[1]["image2"]])))}
    assert scorer.breaks_left([view], pairs, inliers) == []
    assert scorer.repair_stretches(view, pairs, inliers, p) == []


def test_the_scorer_trusts_the_names_of_a_rendered_capture_and_not_the_names_shuffled(
    turntable, tmp_path
):
    """``ConflictScorer.capture_order`` on the rendered turntable's database (no mapping):
    its 32 photos are named in the order they were rendered round the turntable, so the 31
    photos next to each other by name are each a strong pair; with the names shuffled in a
    copy (the evaluation program's ``shuffle_names``: real SQLite, the same ids and pairs) a
    few are, as by chance, and the order is not trusted."""
    inliers = _all_inliers(turntable.database_path)
    pairs = [(pid, *pair_id_to_image_pair(pid)) for pid in inliers if len(inliers[pid])]
    record, _ = ConflictScorer().capture_order(turntable.database_path, pairs, inliers)
    assert record["trusted"] and record["held"] == record["pairs"] == 31
    shuffled = load_example("evaluate_dev_scenes").shuffle_names(turntable, 1, tmp_path)
    record, _ = ConflictScorer().capture_order(shuffled.database_path, pairs, inliers)
    assert not record["trusted"] and record["pairs"] == 31 and record["held"] < 16


def test_an_observation_outside_its_camera_frame_is_placed_in_a_cell_at_the_frame_edge():
    """A camera smaller than its images (keypoints past its width or height, or at negative
    positions) must not carry an observation into another image's cells, or past the last."""
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 500.0, 640, 480
    )
    points = np.random.default_rng(2).uniform(-0.3, 0.3, (60, 3))
    view = array_view(camera, [(0, -8, 0.5), (1, -8, 0.5), (2, -8, 0.5)], points)
    view.obs_xy[:20] = [-35.0, 700.0]  # image 0: left of and below its frame
    view.obs_xy[-20:] = [900.0, -1.0]  # image 2 (the last): right of and above it
    assert view.outside_frame().sum() == 40
    scorer = ConflictScorer()
    scorer._cache = {}
    own, num_cells, offsets = scorer._grids(view)
    assert np.all(own >= offsets[view.obs_image]) and np.all(own < offsets[view.obs_image + 1])
    assert own.max() < num_cells
    inside = ~view.outside_frame()
    assert np.array_equal(view.obs_xy_in_frame()[inside], view.obs_xy[inside])


def test_the_photos_between_two_unused_pairs_of_the_capture_order_are_a_candidate():
    """A ring of 16 photos taken in order (named shuffled, ordered by name): the pairs of
    photos taken one after the other are all used but two, (3, 4) and (11, 12), which the
    model does not use (a fold's seams); the stretch {4..11} between them is a candidate. The
    ring closes (the last photo and the first are a used pair): the end of the order is no
    seam. Without that pair (a capture that does not close a loop) the two stretches to the
    end of the order are candidates too."""
    rng = np.random.default_rng(0)
    names = [f"IMG_{k + 1}.jpg" for k in range(16)]
    rows = rng.permutation(16)  # row r holds photo rows[r]
    order = capture_order([names[k] for k in rows])
    assert rows[order].tolist() == list(range(16))
    node = {int(photo): int(r) for r, photo in enumerate(rows.tolist())}
    edges = np.array([(node[k], node[(k + 1) % 16]) for k in range(16)])
    used = np.ones(16)
    used[[3, 11]] = 0.0  # the seams
    used[7] = 0.49  # less than half its inliers used: a break too
    strength = np.full(16, 100.0)
    strength[7] = 20.0
    breaks = sequence_breaks(order, edges, used, strength, limit=8)
    assert [int(rows[order[k]]) for k in breaks] == [3, 7, 11]
    # At most ``limit``: the strongest pairs first.
    assert [int(rows[order[k]]) for k in sequence_breaks(order, edges, used, strength, 2)] == [
        3,
        11,
    ]
    two = sequence_breaks(order, edges, used, strength, 2)
    assert closes_loop(order, edges, used)
    sides = sequence_sides(order, two, closes_loop(order, edges, used))
    stretches = [sorted(int(rows[r]) for r in np.flatnonzero(s)) for s in sides]
    assert stretches == [list(range(4, 12))]
    # An open capture: photos 16 and 1 do not match.
    assert not closes_loop(order, edges[:15], used[:15])
    sides = sequence_sides(order, two, closed=False)
    stretches = [sorted(int(rows[r]) for r in np.flatnonzero(s)) for s in sides]
    assert list(range(4, 12)) in stretches
    assert list(range(4, 16)) in stretches and list(range(12, 16)) in stretches
    # A ring whose last pair the model does not use: no loop (and that pair is a break).
    unused_wrap = used.copy()
    unused_wrap[15] = 0.0
    assert not closes_loop(order, edges, unused_wrap)
    # Too few photos for a ring, or no candidate pair at all: no loop.
    assert not closes_loop(order[:2], edges, used)
    assert not closes_loop(order, np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    assert sequence_breaks(order, edges, np.ones(16), strength, 8) == []  # nothing unused
    assert sequence_breaks(order, edges, used, strength, 0) == []


def test_two_weak_edges_in_different_pieces_of_a_graph_have_no_part_between_them():
    """A side whose images fall in two pieces (no pair joins them) has a spanning forest; two
    of its weak edges in different trees have nothing between them (a traceback before)."""
    edges = np.array([(0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (6, 7)])  # two chains, unjoined
    weights = np.array([2.0, 9.0, 9.0, 3.0, 9.0, 9.0])
    tree_edges = edges[maximum_spanning_tree(8, edges, weights)]
    assert len(tree_edges) == 6
    first, second = (int(np.flatnonzero((tree_edges == e).all(1))[0]) for e in ([0, 1], [4, 5]))
    assert tree_middle(8, tree_edges, first, second) is None
    sides = candidate_sides(8, edges, weights, max_splits=64, pair_cuts=8)
    assert sides and all(s.dtype == bool and s.shape == (8,) for s in sides)


def test_the_conductance_of_the_weak_link_between_two_cliques_is_the_lowest():
    from xdg_filter.scorers.splits import conductance

    edges, weights = _two_cliques(4, weak=1.0)
    cliques = np.arange(8) < 4
    assert conductance(8, edges, weights, cliques) == pytest.approx(1.0 / (6 * 10 * 2 + 1))
    one_node = np.arange(8) == 0  # the plain cut favours it (30); its volume is small
    assert conductance(8, edges, weights, one_node) == pytest.approx(1.0)
    assert conductance(8, edges, weights, ~cliques) == conductance(8, edges, weights, cliques)
    assert conductance(8, edges, np.zeros(len(edges)), cliques) == float("inf")


def test_of_the_splits_near_the_largest_conflict_the_weakest_cut_is_taken():
    from xdg_filter.scorers.conflict import weakest_near_best

    conflicts = [0.816, 0.81, 0.795, 0.60]
    cuts = [0.30, 0.28, 0.21, 0.05]  # the last cuts weakest but conflicts far less
    assert weakest_near_best(conflicts, cuts, window=0.06) == 2
    assert weakest_near_best(conflicts, cuts, window=0.01) == 1
    assert weakest_near_best(conflicts, cuts, window=0.0) == 0  # the largest conflict alone
    assert weakest_near_best(conflicts, cuts, window=0.5) == 3
    assert weakest_near_best([0.8, 0.8], [0.2, 0.2], window=0.06) == 0  # a tie: the first
    with pytest.raises(ValueError, match="conflict_window"):
        ConflictScorer(conflict_window=-0.1)


def _bound(scorer, conflict, landed, unique):
    """The split's bound as ``split_conflict`` computes it: the conflict less ``bound_z``
    standard errors over its pairs."""
    return scorer.bound_below(conflict, scorer.standard_error(conflict, landed, unique))


def test_the_bound_of_a_split_judged_by_pairs_that_agree_is_its_conflict():
    scorer = ConflictScorer()  # bound_z = 2
    unique = np.array([40.0, 60.0, 100.0])
    landed = 0.8 * unique  # every pair: 80 % in the other side's own cells
    assert _bound(scorer, 0.8, landed, unique) == pytest.approx(0.8)


def test_the_bound_is_the_conflict_less_bound_z_standard_errors_over_the_pairs():
    unique = np.array([50.0, 50.0, 100.0, 20.0])
    landed = np.array([45.0, 10.0, 70.0, 18.0])
    conflict = landed.sum() / unique.sum()
    n = len(unique)
    se = np.sqrt(n / (n - 1) * np.sum((landed - conflict * unique) ** 2)) / unique.sum()
    assert _bound(ConflictScorer(), conflict, landed, unique) == pytest.approx(conflict - 2 * se)
    assert _bound(ConflictScorer(bound_z=1.0), conflict, landed, unique) == pytest.approx(
        conflict - se
    )
    assert _bound(ConflictScorer(bound_z=None), conflict, landed, unique) is None


def test_few_pairs_that_disagree_bound_a_split_lower_than_many_that_agree():
    scorer = ConflictScorer()
    # The same pooled conflict (0.6): six pairs that disagree (0.2 / 1.0) against sixty
    # pairs whose shares spread little (0.55 / 0.65).
    few = np.full(6, 50.0), np.tile([10.0, 50.0], 3)
    many = np.full(60, 50.0), np.tile([27.5, 32.5], 30)
    low = _bound(scorer, 0.6, few[1], few[0])
    high = _bound(scorer, 0.6, many[1], many[0])
    assert low < scorer.min_conflict <= high < 0.6
    # One pair gives no spread to bound it by: no verdict, whatever its share.
    assert _bound(scorer, 0.95, np.array([95.0]), np.array([100.0])) == 0.0
    # A bound is a share: never below 0.
    assert _bound(scorer, 0.1, np.array([0.0, 20.0]), np.array([100.0, 100.0])) == 0.0


def test_a_bound_of_zero_or_fewer_standard_errors_is_refused():
    with pytest.raises(ValueError, match="bound_z must be > 0"):
        ConflictScorer(bound_z=0.0)
    assert ConflictScorer(bound_z=None).bound_z is None


def test_the_angle_between_two_rays_is_taken_at_each_point():
    centers = np.array([[0.0, -6.0, 0.0], [6.0, 0.0, 0.0], [0.0, -12.0, 0.0]])
    points = np.array([[0.0, 0.0, 0.0], [0.0, -3.0, 0.0]])
    cosine = rays_between(centers, 0, 1, points)
    assert cosine[0] == pytest.approx(0.0, abs=1e-12)  # 90 degrees round the origin
    assert cosine[1] == pytest.approx(-3.0 / np.hypot(6.0, 3.0))  # (0, -3): rays (0, -3), (6, 3)
    # Cameras 0 and 2 on one line through the points: the same side of both, and a point
    # between the two cameras seen from opposite sides.
    assert rays_between(centers, 0, 2, points) == pytest.approx([1.0, 1.0])
    assert rays_between(centers, 0, 2, np.array([[0.0, -9.0, 0.0]])) == pytest.approx([-1.0])


def test_a_point_counts_as_visible_only_to_an_image_that_looks_at_it_from_near_the_same_side():
    """Step 3's ``max_view_angle`` (off by default): image 1 looks at the points 20 degrees
    round from image 0, image 2 90 degrees round; all three observe every point, so without the
    angle all of 0's points are visible to both, with it (40 degrees) only to image 1."""
    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 500.0, 640, 480
    )
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.3, 0.3, (150, 3))
    round_ = [np.radians(a) for a in (0.0, 20.0, 90.0)]
    centers = [(8 * np.sin(a), -8 * np.cos(a), 0.5) for a in round_]
    view = array_view(camera, centers, points)
    counts = {}
    for angle in (40.0, None):
        scorer = ConflictScorer(max_view_angle=angle)
        scorer._cache = {}
        counts[angle] = [len(scorer.direction_entries(view, 0, j)[0]) for j in (1, 2)]
    assert counts[None][0] == counts[None][1] > 100
    assert counts[40.0] == [counts[None][0], 0]


@pytest.mark.parametrize("angle", [0.0, -10.0, 181.0])
def test_a_view_angle_out_of_range_is_refused(angle):
    with pytest.raises(ValueError, match="max_view_angle"):
        ConflictScorer(max_view_angle=angle)


def test_the_spectral_order_puts_each_clique_on_one_side():
    edges, weights = _two_cliques(6, weak=1.0)
    order = spectral_order(12, edges, weights)
    assert set(order[:6].tolist()) in ({0, 1, 2, 3, 4, 5}, {6, 7, 8, 9, 10, 11})


def test_the_scorer_is_picked_by_name():
    assert make_scorer("conflict", ScorerOptions()).name == "conflict"


def test_a_fold_without_unique_structure_is_kept_and_the_database_is_only_read(synthetic):
    """Every 3D point of the synthetic copies is duplicated: nothing unique can conflict, so
    the scorer judges every pair and keeps every pair, and says so; the file is unchanged."""
    digest = hashlib.sha256(synthetic.database.read_bytes()).hexdigest()
    scorer = ConflictScorer()
    scores = scorer.score(_inputs(synthetic.database)).p_match
    assert set(scores.values()) == {1.0}
    assert scorer.details["pairs_judged"] == len(scores)
    assert scorer.details["rounds"][0]["splits"] == []
    assert hashlib.sha256(synthetic.database.read_bytes()).hexdigest() == digest


def test_pairs_of_images_outside_every_model_are_kept_and_counted(synthetic):
    inputs = _inputs(synthetic.database)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    p, details = ConflictScorer().score_models([], pairs, {})
    assert set(p.values()) == {1.0}
    assert details["pairs_judged"] == 0 and details["pairs_not_judged_kept"] == len(pairs)


def test_a_pair_in_two_models_is_judged_once(synthetic):
    """pycolmap can make a second model of images the first holds (the near-symmetric box,
    seed 12: 32 + 4 of 32 images): a pair inside both is one pair judged (the count of pairs
    kept unjudged went below zero)."""
    from xdg_filter.scorers.conflict import first_reconstruction

    inputs = _inputs(synthetic.database)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(synthetic.database)
    models, _ = first_reconstruction(synthetic.database, None)
    _, once = ConflictScorer().score_models(models[:1], pairs, inliers)
    _, twice = ConflictScorer().score_models([models[0], models[0]], pairs, inliers)
    assert twice["pairs_judged"] == once["pairs_judged"] > 0
    assert twice["pairs_not_judged_kept"] == once["pairs_not_judged_kept"] >= 0


@pytest.fixture(scope="module")
def turntable(tmp_path_factory):
    from xdg_filter.demo.build import build_demo
    from xdg_filter.demo.objects import ObjectSceneOptions

    return build_demo(tmp_path_factory.mktemp("turntable") / "scene", ObjectSceneOptions())


@pytest.mark.slow
def test_the_turntable_folded_unfiltered_maps_correctly_in_one_model_after_the_scorer(
    turntable, tmp_path
):
    from xdg_filter.demo.build import neutralise_pairs, run_mapping
    from xdg_filter.demo.fold import fold_report

    plain = tmp_path / "plain"
    plain.mkdir()
    shutil.copy(turntable.database_path, plain / "database.db")
    unfiltered = fold_report(
        run_mapping(plain / "database.db", turntable.image_path, plain / "sparse"), turntable
    )
    assert unfiltered.folded

    inputs = _inputs(turntable.database_path, turntable.image_path)
    scorer = ConflictScorer()
    scores = scorer.score(inputs).p_match
    removed = [pid for pid, p in scores.items() if p < 0.8]
    doppelgangers = set(turntable.doppelganger_pair_ids)
    # The fold's split is judged by dozens of pairs that agree: its bound (step 3) sits just
    # below its conflict (the first model of seed 0: 0.971 over 193 pairs across, bound 0.969).
    (split,) = scorer.details["rounds"][0]["splits"]
    assert split["pairs_across"] >= 20
    assert scorer.min_conflict <= split["bound"] <= split["conflict"] < split["bound"] + 0.05
    assert type(split["bound"]) is float  # the JSON report's number, not numpy's
    assert split["standing"] >= 3 * scorer.level_z  # far above the model's other cuts
    # The rounds remove the pairs the fold used; step 8 those the repaired model contradicts
    # (measured on seed 0: 114-115 of 115 removed in all; > 80 % before step 8).
    assert len(set(removed) & doppelgangers) >= 0.95 * len(doppelgangers)
    # A pair across the fold gets p = the share of its inliers the fold did not fuse, so a
    # *mixed* pair (half or more of its inliers true, the rest doppelganger matches: not
    # labelled a doppelganger) is removed when over a fifth of its inliers are doppelganger
    # matches. Measured: 11 such pairs of 111 removed (53-67 % true), 110 on CI. A pair with
    # four fifths of its inliers true or more is kept.
    true_share = {pair.pair_id: pair.true_inlier_ratio for pair in turntable.pairs}
    assert max(true_share[pid] for pid in removed) < 0.8

    filtered = tmp_path / "filtered"
    filtered.mkdir()
    shutil.copy(turntable.database_path, filtered / "database.db")
    neutralise_pairs(filtered / "database.db", removed)
    report = fold_report(
        run_mapping(filtered / "database.db", turntable.image_path, filtered / "sparse"),
        turntable,
    )
    assert report.one_model, report.summary()
    assert report.models[0].num_reg_images == len(turntable.images)


@pytest.mark.slow
def test_the_near_symmetric_box_on_a_plain_table_is_repaired_by_a_capture_order_split(tmp_path):
    """No context round the box: its fold lays two half rings of views on each other, and no
    cut of the camera graph separates them (the doppelganger pairs between the layers weigh
    as much as the true pairs within). The photos between the fold's two seams in capture
    order are one layer (measured on seeds 0-9: conflict 0.64-0.70); without that candidate
    source the scene stays folded (0 of 10 seeds). With the photos' names shuffled the
    capture order is no evidence: the scores are those without it."""
    from xdg_filter.demo.build import build_demo, neutralise_pairs, run_mapping
    from xdg_filter.demo.fold import fold_report
    from xdg_filter.demo.objects import ObjectSceneOptions

    box = build_demo(tmp_path / "scene", ObjectSceneOptions(kind="symmetric"))
    inputs = _inputs(box.database_path, box.image_path)
    reports = {}
    for label, scorer in (("on", ConflictScorer()), ("off", ConflictScorer(sequence_breaks=0))):
        scores = scorer.score(inputs).p_match
        removed = [pid for pid, p in scores.items() if p < 0.8]
        folder = tmp_path / label
        folder.mkdir()
        shutil.copy(box.database_path, folder / "database.db")
        neutralise_pairs(folder / "database.db", removed)
        reports[label] = fold_report(
            run_mapping(folder / "database.db", box.image_path, folder / "sparse"), box
        )
        splits = [s for r in scorer.details["rounds"] for s in r["splits"]]
        if label == "on":
            assert splits and splits[0]["source"] == "capture order"
            assert len(set(removed) & set(box.doppelganger_pair_ids)) >= 0.95 * len(
                box.doppelganger_pair_ids
            )
        else:
            assert splits == []
    assert reports["on"].one_model, reports["on"].summary()
    assert reports["off"].folded
    # Photos named in no order of capture (the same database, its names shuffled): the capture
    # order is then no evidence, and it changes nothing — the scores are those without it.
    shuffled = tmp_path / "shuffled.db"
    shutil.copy(box.database_path, shuffled)
    connection = sqlite3.connect(shuffled)
    ids = [row[0] for row in connection.execute("SELECT image_id FROM images")]
    order = np.random.default_rng(7).permutation(len(ids))
    with connection:
        for image_id in ids:
            connection.execute(
                "UPDATE images SET name = ? WHERE image_id = ?", (f"_{image_id}", image_id)
            )
        for image_id, k in zip(ids, order.tolist(), strict=True):
            connection.execute(
                "UPDATE images SET name = ? WHERE image_id = ?", (f"photo_{k:03d}.png", image_id)
            )
    connection.close()
    named = _inputs(shuffled)
    on, off = ConflictScorer(), ConflictScorer(sequence_breaks=0)
    assert on.score(named).p_match == off.score(named).p_match
    assert all(s["source"] == "camera graph" for r in on.details["rounds"] for s in r["splits"])


@pytest.mark.slow
def test_inside_the_sides_of_the_folds_split_only_doppelganger_pairs_are_contradicted(turntable):
    """Step 5, inside the sides: in the turntable's folded first reconstruction the fold's
    split is taken, and the pairs between two images of one side that the model contradicts
    are doppelganger pairs the split left (measured on seeds 0-10 of every rendered kind: 870
    of 891 such pairs were doppelgangers, 16 had four fifths of their inliers true, none of
    them on a turntable). Turned off, the same round removes fewer pairs."""
    from xdg_filter.scorers.conflict import first_reconstruction

    inputs = _inputs(turntable.database_path, turntable.image_path)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(turntable.database_path)
    models, _ = first_reconstruction(turntable.database_path, turntable.image_path)
    views = [ModelView.from_reconstruction(m) for m in models]
    scorer = ConflictScorer()
    view = max(views, key=lambda v: v.num_images)
    inside = pairs_inside(view, pairs)
    pair_ids = np.array([x[0] for x in inside])
    edges = np.array([(x[1], x[2]) for x in inside])
    scorer._cache = {}
    matches = [inliers.get(int(q)) for q in pair_ids]
    used, weight = scorer.pair_usage(view, edges, matches)
    taken = scorer.find_splits(view, edges, weight, np.arange(view.num_images), 0, used)
    assert taken, "the fold's split"
    for split in taken:  # the seam's true pairs, which the fold could not explain, stay
        _, values = scorer.across_scores(view, edges, split, used)
        assert np.sum(values >= 0.8) >= 10
    found = scorer.contradicted_within(view, edges, matches, taken)
    assert len(found) >= 5
    doppelgangers = set(turntable.doppelganger_pair_ids)
    true_share = {pair.pair_id: pair.true_inlier_ratio for pair in turntable.pairs}
    for k, value in found:
        assert value < scorer.contradicted_share
        assert true_share[int(pair_ids[k])] < 0.8
    assert sum(int(pair_ids[k]) in doppelgangers for k, _ in found) >= 0.9 * len(found)
    # No pair across a split, and every pair is inside one side of every taken split.
    for split in taken:
        a, b = set(split.group.tolist()), set(split.other.tolist())
        for k, _ in found:
            i, j = edges[k].tolist()
            assert not ({i, j} & a and {i, j} & b)

    p_on, details_on = scorer.score_models(views, pairs, inliers)
    p_off, details_off = ConflictScorer(contradicted_inside=False).score_models(
        views, pairs, inliers
    )
    assert details_on["contradicted_inside"] == len(found)
    assert details_off["contradicted_inside"] == 0
    removed_on = {q for q, v in p_on.items() if v < 0.8}
    removed_off = {q for q, v in p_off.items() if v < 0.8}
    assert removed_on == removed_off | {int(pair_ids[k]) for k, _ in found}
    assert len(removed_on) > len(removed_off)


@pytest.fixture(scope="module")
def turntable_known(turntable, tmp_path_factory):
    """The turntable's correct model: mapped without its doppelganger pairs."""
    from xdg_filter.demo.build import neutralise_pairs, run_mapping
    from xdg_filter.demo.fold import fold_report

    folder = tmp_path_factory.mktemp("turntable-known")
    shutil.copy(turntable.database_path, folder / "database.db")
    neutralise_pairs(folder / "database.db", turntable.doppelganger_pair_ids)
    models = run_mapping(folder / "database.db", turntable.image_path, folder / "sparse")
    assert fold_report(models, turntable).one_model
    return models[0]


def _true_pairs_on(scene, model):
    """The scene's true pairs (pair_id, image_id1, image_id2), every pair's inliers, the model as
    a view, and the edges (image rows) and inliers of the true pairs inside it."""
    doppelgangers = set(scene.doppelganger_pair_ids)
    pairs = [
        (c.pair_id, c.image_id1, c.image_id2)
        for c in _inputs(scene.database_path).candidates
        if c.pair_id not in doppelgangers
    ]
    inliers = _all_inliers(scene.database_path)
    view = ModelView.from_reconstruction(model)
    inside = pairs_inside(view, pairs)
    edges = np.array([(x[1], x[2]) for x in inside])
    return pairs, inliers, view, edges, [inliers.get(x[0]) for x in inside]


@pytest.mark.slow
def test_no_split_of_a_correct_model_is_taken_when_it_would_keep_no_pair_across(
    turntable, turntable_known
):
    """The correct model with its true pairs only (what a round sees once the doppelganger
    pairs are gone) uses every pair, so a split of it would remove every pair across it and
    make two models of one: with ``min_conflict`` lowered until splits of it qualify, none is
    taken; without the rule they are, each removing every pair across."""
    pairs, inliers, view, edges, matches = _true_pairs_on(turntable, turntable_known)
    rows = np.arange(view.num_images)
    # The rule alone: the conflict itself against min_conflict, not its bound or standing.
    loose = ConflictScorer(min_conflict=0.25, keep_across=False, bound_z=None, level_z=None)
    loose._cache = {}
    used, weight = loose.pair_usage(view, edges, matches)
    cut = loose.find_splits(view, edges, weight, rows, 0, used)
    assert cut, "a lowered min_conflict finds splits of the correct model"
    for split in cut:
        _, values = loose.across_scores(view, edges, split, used)
        assert np.all(values < 0.8)  # each removes every pair across it
    guarded = ConflictScorer(min_conflict=0.25, bound_z=None, level_z=None)
    guarded._cache = {}
    assert guarded.find_splits(view, edges, weight, rows, 0, used) == []
    p, details = guarded.score_models([view], pairs, inliers)
    assert details["splits"] == []


@pytest.mark.slow
def test_a_split_of_a_correct_model_that_reaches_min_conflict_stands_too_little_above_its_level(
    turntable, turntable_known, turntable_fold
):
    """Step 3's ``level_z`` on the turntable's correct model, every candidate pair with it (the
    doppelganger pairs too, which it does not use: each split keeps pairs across it, so
    ``keep_across`` takes none away). With ``min_conflict`` halved, the bound alone takes a
    split of it; none of them stands ``level_z`` standard errors above the search's level
    (the median conflict of its candidates). The fold's split of the first model stands
    several times as far above its own."""
    inputs = _inputs(turntable.database_path)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(turntable.database_path)
    correct = [ModelView.from_reconstruction(turntable_known)]
    low = ConflictScorer().min_conflict / 2
    _, bound_only = ConflictScorer(min_conflict=low, level_z=None).score_models(
        correct, pairs, inliers
    )
    assert bound_only["splits"], "half of min_conflict takes a split of the correct model"
    _, both = ConflictScorer(min_conflict=low).score_models(correct, pairs, inliers)
    assert both["splits"] == []
    models, _, taken = turntable_fold
    scorer = ConflictScorer()
    scorer._cache = {}
    (fold,) = taken
    view = ModelView.from_reconstruction(models[0])
    inside = pairs_inside(view, pairs)
    edges = np.array([(x[1], x[2]) for x in inside])
    used, weight = scorer.pair_usage(view, edges, [inliers.get(x[0]) for x in inside])
    (split, *_) = scorer.find_splits(view, edges, weight, np.arange(view.num_images), 0, used)
    assert split.standing > 3 * scorer.level_z
    assert split.measure == fold[0]


def test_the_standard_error_of_a_split_is_read_over_its_pairs():
    """The spread that the bound (``bound_z``) and the standing (``level_z``) read: none for one
    pair; nothing for pairs that agree; the bound is the conflict less ``bound_z`` of it."""
    error = ConflictScorer.standard_error
    assert error(0.5, np.array([50.0]), np.array([100.0])) is None
    assert error(0.5, np.array([10.0, 50.0]), np.array([20.0, 100.0])) == 0.0
    landed, unique = np.array([10.0, 30.0, 80.0]), np.array([100.0, 100.0, 100.0])
    conflict = 0.4
    assert error(conflict, landed, unique) == pytest.approx(
        np.sqrt(3 / 2 * np.sum((landed - conflict * unique) ** 2)) / 300.0
    )
    assert _bound(ConflictScorer(bound_z=1.5), conflict, landed, unique) == pytest.approx(
        conflict - 1.5 * error(conflict, landed, unique)
    )


@pytest.mark.parametrize("level_z", [0.0, -1.0])
def test_a_level_z_of_zero_or_less_is_refused(level_z):
    with pytest.raises(ValueError, match="level_z must be > 0"):
        ConflictScorer(level_z=level_z)


@pytest.mark.slow
def test_the_view_angle_keeps_every_split_of_a_correct_model_far_below_min_conflict(
    turntable, turntable_known
):
    """Step 3's ``max_view_angle`` on the correct model with its true pairs only: the camera
    graph's candidate splits conflict through pairs that look at the object from far round
    (the surface gives other features there), so counted at every angle their bounds come
    nearer ``min_conflict``; within 40 degrees every one stays under half of it (measured,
    seed 0: the largest bound 0.12 within 40 degrees, 0.27 at every angle). Off by default: it
    also hides the folds of some duplicated scenes that only wide-angle pairs show (README)."""
    _, _, view, edges, matches = _true_pairs_on(turntable, turntable_known)
    rows = np.arange(view.num_images)
    largest = {}
    for angle in (40.0, None):
        scorer = ConflictScorer(max_view_angle=angle)
        scorer._cache = {}
        _, weight = scorer.pair_usage(view, edges, matches)
        strong = weight > 0
        sides = candidate_sides(view.num_images, edges[strong], weight[strong], 64, 8)
        bounds = [
            scorer.split_conflict(view, edges, rows[side], rows[~side])[2] or 0.0
            for side in sides
            if 2 <= side.sum() <= len(side) - 2
        ]
        assert len(bounds) > 20
        largest[angle] = max(bounds)
    assert largest[40.0] < 0.5 * ConflictScorer().min_conflict
    assert largest[None] > largest[40.0] + 0.08


@pytest.mark.slow
def test_the_correct_model_contradicts_the_doppelganger_pairs_and_no_true_pair(
    turntable, turntable_known
):
    """Step 8 on the correct model: no pair with four fifths of its inliers true or more falls
    below the contradicted share (0.5); nearly every doppelganger pair does (measured: all
    115 of seed 0)."""
    inputs = _inputs(turntable.database_path)  # every verified pair, the doppelgangers too
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(turntable.database_path)
    scorer = ConflictScorer()
    shares = scorer.contradicted([ModelView.from_reconstruction(turntable_known)], pairs, inliers)
    assert len(shares) >= 0.9 * len(pairs)  # the rest: too few inliers on 3D points
    true_share = {pair.pair_id: pair.true_inlier_ratio for pair in turntable.pairs}
    pure = [v for pid, v in shares.items() if true_share[pid] >= 0.8]
    assert min(pure) >= scorer.contradicted_share
    doppelgangers = [pid for pid in turntable.doppelganger_pair_ids if pid in shares]
    below = sum(shares[pid] < scorer.contradicted_share for pid in doppelgangers)
    assert below >= 0.95 * len(doppelgangers)


def _groups(num_images: int, edges) -> int:
    """How many groups of images ``edges`` (image rows) join (single images count)."""
    parent = list(range(num_images))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a

    for a, b in np.asarray(edges).reshape(-1, 2).tolist():
        parent[find(a)] = find(b)
    return len({find(a) for a in range(num_images)})


def test_the_inliers_that_join_an_image_are_as_many_as_the_mapper_registers_it_through():
    from xdg_filter.scorers.consistency import JOIN_INLIERS

    mapper = pycolmap.IncrementalPipelineOptions().mapper
    assert mapper.abs_pose_min_num_inliers == JOIN_INLIERS


def test_the_removed_edge_that_joins_a_group_cut_off_best_stays_and_no_other():
    """Step 8's guard (``rejoining``): two cliques whose every strong edge between them is
    removed get back the one the model explains best (first in the order), and only it; with
    a strong edge between them kept, none comes back."""
    from xdg_filter.scorers.consistency import rejoining

    edges, _ = _two_cliques(4, 1.0)
    inside = edges[:-1]
    removed = np.array([(3, 4), (0, 5), (2, 6)])
    order = np.array([1, 0, 2])  # (0, 5) explains most of its inliers, then (3, 4)
    assert rejoining(8, inside, removed, order) == [1]
    assert rejoining(8, np.concatenate([inside, [(1, 7)]]), removed, order) == []
    assert rejoining(8, inside, removed[:0], order[:0]) == []


@pytest.mark.slow
def test_step_8_cuts_no_correct_model_apart(turntable, turntable_known):
    """Step 8 told to remove every strong pair between a stretch of the turntable's ring and
    the rest (with the shares the correct model gives them) would leave the stretch joined by
    no pair strong enough to register an image through: the guard keeps one, the one whose
    inliers the model explains most, and no other; a removal that cuts nothing keeps none,
    and neither does one of pairs the model mostly contradicts."""
    from xdg_filter.scorers.consistency import JOIN_INLIERS, JOIN_SHARE

    pairs, inliers, view, _, _ = _true_pairs_on(turntable, turntable_known)
    scorer = ConflictScorer()
    shares = scorer.contradicted([view], pairs, inliers)
    stretch = set(range(8))  # image rows of eight neighbouring views
    strong = [x for x in pairs_inside(view, pairs) if len(inliers[x[0]]) >= JOIN_INLIERS]
    cut = {pid: shares[pid] for pid, a, b in strong if (a in stretch) != (b in stretch)}
    assert len(cut) >= 2 and _groups(view.num_images, [x[1:] for x in strong]) == 1
    after = [(a, b) for pid, a, b in strong if pid not in cut]
    assert _groups(view.num_images, after) == 2  # the removals alone cut the model
    assert min(cut.values()) >= JOIN_SHARE  # true pairs: the model explains most inliers
    best = max(cut, key=lambda pid: cut[pid] * len(inliers[pid]))
    assert scorer.rejoined([view], pairs, inliers, cut) == {best}
    one = dict([next(iter(cut.items()))])
    assert scorer.rejoined([view], pairs, inliers, one) == set()
    # Pairs the model mostly contradicts join nothing it keeps: a group that only such pairs
    # join is where they, or the group, are wrong.
    mostly_wrong = {pid: 0.9 * JOIN_SHARE for pid in cut}
    assert scorer.rejoined([view], pairs, inliers, mostly_wrong) == set()


class _EveryPairInside(ConflictScorer):
    """A scorer whose step 5 finds every pair inside the sides contradicted, each with the
    share ``share`` (below tau: each goes)."""

    def __init__(self, share: float, **settings):
        super().__init__(**settings)
        self.share = share

    def contradicted_within(self, view, edges, matches, taken):
        found = super().contradicted_within(view, edges, matches, taken)
        side = np.zeros(view.num_images, dtype=np.int64)
        for number, split in enumerate(taken):
            side[split.group], side[split.other] = 2 * number + 1, 2 * number + 2
        within = np.flatnonzero(side[edges[:, 0]] == side[edges[:, 1]])
        assert {k for k, _ in found} <= set(within.tolist())
        return [(int(k), self.share) for k in within]


@pytest.mark.slow
def test_inside_the_sides_the_contradicted_pairs_leave_no_group_unjoined(turntable, turntable_fold):
    """Step 5 told that every pair inside the sides of the fold's split is contradicted, the
    model explaining 60 % of each one's inliers (a contradicted share above its default): the
    guard (``rejoin``, the default) keeps as few of them as leave the model's images in the
    groups that the split's own removals leave (joined by pairs strong enough to register an
    image through), and the round counts them; off, every one goes and the sides fall apart.
    Told 30 %, the guard keeps none either."""
    from xdg_filter.scorers.consistency import JOIN_INLIERS

    models, pairs, _ = turntable_fold
    inliers = _all_inliers(turntable.database_path)
    (view,) = [ModelView.from_reconstruction(m) for m in models]
    inside = pairs_inside(view, pairs)

    def groups_kept(p):
        strong = [(a, b) for pid, a, b in inside if len(inliers[pid]) >= JOIN_INLIERS]
        kept = [
            (a, b) for pid, a, b in inside if p[pid] >= 0.8 and len(inliers[pid]) >= JOIN_INLIERS
        ]
        assert len(kept) < len(strong)
        return _groups(view.num_images, kept)

    split_only, _ = ConflictScorer(contradicted_inside=False).score_models(models, pairs, inliers)
    guarded, details = _EveryPairInside(0.6).score_models(models, pairs, inliers)
    bare, bare_details = _EveryPairInside(0.6, rejoin=False).score_models(models, pairs, inliers)
    assert groups_kept(bare) > groups_kept(split_only)  # the sides fall apart
    assert bare_details["rejoined"] == 0
    assert groups_kept(guarded) == groups_kept(split_only)
    assert details["rejoined"] == groups_kept(bare) - groups_kept(split_only)
    # Pairs the model mostly contradicts (share below JOIN_SHARE) go, joining or not.
    wrong, wrong_details = _EveryPairInside(0.3).score_models(models, pairs, inliers)
    assert wrong_details["rejoined"] == 0 and groups_kept(wrong) == groups_kept(bare)


@pytest.fixture(scope="module")
def turntable_fold(turntable):
    """The turntable's first (folded) model and the splits the scorer takes in it, as step 6
    records them: (measure, image ids of one side, of the other, conflict)."""
    models, _ = first_reconstruction(turntable.database_path, turntable.image_path)
    pairs = [
        (c.pair_id, c.image_id1, c.image_id2) for c in _inputs(turntable.database_path).candidates
    ]
    _, details = ConflictScorer().score_models(models, pairs, _all_inliers(turntable.database_path))
    return models, pairs, details["taken_groups"]


@pytest.mark.slow
def test_the_folds_split_is_confirmed_by_the_correct_model_and_refuted_by_the_fold(
    turntable, turntable_known, turntable_fold
):
    """Step 6's check: the fold's two groups, in a model that places them correctly, no longer
    claim the same places (their conflict falls); checked against the folded model itself the
    conflict does not fall (it is the same): refuted. Groups that no model holds together
    (here: images of neither side registered) are refuted too, with no conflict after."""
    models, pairs, taken = turntable_fold
    inliers = _all_inliers(turntable.database_path)
    (fold,) = taken
    measure, ids_a, ids_b, conflict = fold
    assert conflict > 0.9 and len(ids_a) + len(ids_b) == len(turntable.images)
    scorer = ConflictScorer()
    correct = ModelView.from_reconstruction(turntable_known)
    assert scorer.refuted_splits([correct], pairs, inliers, taken) == []
    folded = [ModelView.from_reconstruction(m) for m in models]
    ((bar, record),) = scorer.refuted_splits(folded, pairs, inliers, taken)
    assert bar == measure
    assert record == {
        "images": [len(ids_a), len(ids_b)],
        "conflict": round(conflict, 3),
        "after": round(conflict, 3),
    }
    elsewhere = (measure, [10_001, 10_002], [10_003, 10_004], conflict)
    ((_, apart),) = scorer.refuted_splits([correct], pairs, inliers, [elsewhere])
    assert apart["after"] is None


@pytest.mark.slow
def test_no_split_as_weak_as_a_refuted_one_is_taken_again(turntable, turntable_fold):
    """The bar (step 6): once a split was refuted, every split whose bound is at most its bound
    is passed over -- the fold's split of the turntable's first model too when the bar is
    its bound; just below it, it is taken as before."""
    models, pairs, taken = turntable_fold
    inliers = _all_inliers(turntable.database_path)
    ((measure, *_),) = taken
    scorer = ConflictScorer()
    scorer._bar = measure
    _, details = scorer.score_models(models, pairs, inliers)
    assert details["taken_groups"] == [] and details["splits"] == []
    scorer._bar = measure - 1e-6
    _, details = scorer.score_models(models, pairs, inliers)
    assert [t[0] for t in details["taken_groups"]] == [measure]


@pytest.mark.slow
def test_only_the_splits_of_whole_models_are_checked_unless_every_split_is_asked_for(
    turntable, turntable_fold
):
    """``verify_splits``: "top" (the default) records for step 6's check the splits of whole
    models only, "all" every split taken, sub-splits of a side too, None none. On the
    turntable's first model with the bound alone lowered to 0.25 (``level_z`` off) the search
    also takes sub-splits inside the fold's sides."""
    models, pairs, _ = turntable_fold
    inliers = _all_inliers(turntable.database_path)
    recorded = {}
    for mode in ("top", "all", None):
        scorer = ConflictScorer(min_conflict=0.25, level_z=None, verify_splits=mode)
        _, details = scorer.score_models(models, pairs, inliers)
        recorded[mode] = details["taken_groups"]
        assert len(details["splits"]) >= 2  # the fold's split and at least one inside a side
        if mode == "all":
            assert len(recorded[mode]) == len(details["splits"])
    ((_, ids_a, ids_b, _),) = recorded["top"]
    assert len(ids_a) + len(ids_b) == len(turntable.images)  # the whole model's split
    assert recorded["all"][0] == recorded["top"][0]
    assert recorded[None] == []


def test_an_unknown_way_to_verify_splits_is_refused():
    with pytest.raises(ValueError, match="verify_splits must be 'top', 'all' or None"):
        ConflictScorer(verify_splits=True)


def _moved_to_its_twins_place(turntable, rec):
    """The turntable's correct model with one image of copy A moved to its twin's place (the
    half turn, in the model's frame), observing nothing there; and every verified pair of the
    model's images: (view, moved row, pairs [(pair_id, row1, row2)], inliers)."""
    view, pairs, inliers = _view_and_pairs(turntable, rec)
    moved = next(k for k, n in enumerate(view.names) if turntable.images[n].copy == "A")
    _to_twins_place(turntable, rec, view, [moved])
    return view, moved, pairs, inliers


def _view_and_pairs(turntable, rec):
    """The model as a view, every verified pair of its images [(pair_id, row1, row2)] (the
    doppelgangers too) and every pair's inliers."""
    view = ModelView.from_reconstruction(rec)
    inputs = _inputs(turntable.database_path)
    inliers = _all_inliers(turntable.database_path)
    row = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    pairs = [
        (c.pair_id, row[c.image_id1], row[c.image_id2])
        for c in inputs.candidates
        if c.image_id1 in row and c.image_id2 in row
    ]
    return view, pairs, inliers


def _to_twins_place(turntable, rec, view, rows) -> None:
    """Move the images ``rows`` of ``view`` to their twin's place (the half turn, in the
    model's frame); registered there they would observe none of the points they observe at
    their true place."""
    from xdg_filter.demo.fold import similarity_from_poses

    names = [rec.images[int(i)].name for i in view.image_ids]
    truth = [turntable.images[n] for n in names]
    scale, rotation, shift = similarity_from_poses(
        view.cam_from_world[:, :, :3],
        np.stack([rec.images[int(i)].projection_center() for i in view.image_ids]),
        np.stack([t.cam_from_world.rotation.matrix() for t in truth]),
        np.stack([t.center for t in truth]),
    )
    R, t = turntable.copy_rotation, turntable.copy_translation
    R_model = rotation.T @ R @ rotation
    t_model = rotation.T @ (R @ shift + t - shift) / scale
    for moved in rows:
        pose = view.cam_from_world[moved]
        twin = pose[:, :3] @ R_model.T
        view.cam_from_world[moved] = np.hstack([twin, (pose[:, 3] - twin @ t_model)[:, None]])
        view.keypoint_point[moved] = np.full_like(view.keypoint_point[moved], -1)


@pytest.mark.slow
def test_an_image_moved_to_its_twins_place_is_found_and_nothing_else(turntable, turntable_known):
    """Re-localisation against the finished model (step 7): in the correct model of the
    turntable (mapped without its doppelganger pairs) no image is explained better elsewhere;
    one image moved to its twin's place (the half turn, in the model's frame) is, alone, and
    its true pairs fit the better pose while its doppelganger pairs do not."""
    from xdg_filter.scorers.relocalise import misplaced_images

    view = ModelView.from_reconstruction(turntable_known)
    _, _, pairs, inliers = _moved_to_its_twins_place(turntable, turntable_known)
    edges = np.array([(a, b) for _, a, b in pairs])
    matches = [inliers.get(pid) for pid, _, _ in pairs]
    assert misplaced_images(view, edges, matches, ratio=1.5) == []

    view, moved, _, _ = _moved_to_its_twins_place(turntable, turntable_known)
    found = misplaced_images(view, edges, matches, ratio=1.5)
    assert [f.row for f in found] == [moved]
    assert found[0].elsewhere >= 1.5 * found[0].support
    true_share = {q.pair_id: q.true_inlier_ratio for q in turntable.pairs}
    ids = [pairs[k][0] for k in found[0].edges.tolist()]
    fits = dict(zip(ids, found[0].fits.tolist(), strict=True))
    true_ids = [q for q in ids if true_share[q] >= 0.8]
    doppelgangers = [q for q in ids if true_share[q] < 0.5]
    assert true_ids and doppelgangers
    assert sum(fits[q] for q in true_ids) >= 0.8 * len(true_ids)
    assert not any(fits[q] for q in doppelgangers)


@pytest.mark.slow
def test_a_misplaced_image_gets_back_the_set_aside_pairs_that_fit_its_better_place(
    turntable, turntable_known
):
    """Step 7 reads the pairs an earlier round set aside too: the true pairs of an image at its
    twin's place that a round removed come back (``restored_pair_ids``), its doppelganger pairs
    do not, and the pairs still alive are scored as before."""
    view, moved, pairs, inliers = _moved_to_its_twins_place(turntable, turntable_known)
    true_share = {q.pair_id: q.true_inlier_ratio for q in turntable.pairs}
    ids = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    by_id = [(pid, int(view.image_ids[a]), int(view.image_ids[b])) for pid, a, b in pairs]
    mine = [x for x in by_id if moved in (ids[x[1]], ids[x[2]])]
    aside = [x for x in mine if true_share[x[0]] >= 0.8] + [
        x for x in mine if true_share[x[0]] < 0.5
    ][:3]
    alive = [x for x in by_id if x not in aside]
    scorer = ConflictScorer(min_conflict=0.99)  # no split: step 7 alone
    p, details = scorer.score_models([view], alive, inliers, aside)
    assert [m["image_id"] for m in details["misplaced_images"]] == [int(view.image_ids[moved])]
    restored = set(details["restored_pair_ids"])
    back = [x[0] for x in aside if true_share[x[0]] >= 0.8]
    assert len(restored & set(back)) >= 0.8 * len(back)
    assert not restored - set(back)  # no doppelganger pair comes back
    assert details["misplaced_images"][0]["pairs_restored"] == len(restored)
    assert set(p) == {x[0] for x in alive}  # set-aside pairs get no score, only a way back

    # Without the set-aside pairs nothing can come back.
    _, without = scorer.score_models([view], alive, inliers)
    assert without["restored_pair_ids"] == []


@pytest.mark.slow
def test_step_8_leaves_the_pairs_of_an_image_the_last_round_found_misplaced(
    turntable, turntable_known
):
    """When the last round finds an image at its twin's place, no mapping follows: the model
    step 8 would judge its pairs on still holds it there, so step 8 leaves them to step 7's
    verdict (the pairs that fit its better place stay, the others go)."""
    view, moved, pairs, inliers = _moved_to_its_twins_place(turntable, turntable_known)
    by_id = [(pid, int(view.image_ids[a]), int(view.image_ids[b])) for pid, a, b in pairs]
    true_share = {q.pair_id: q.true_inlier_ratio for q in turntable.pairs}
    mine = [x[0] for x in by_id if int(view.image_ids[moved]) in (x[1], x[2])]
    # No split, no second mapping; step 8 alone (step 10 would map the image's stretch again
    # and cut its pairs to the rest; step 10's tests are below).
    scorer = ConflictScorer(min_conflict=0.99, max_rounds=1, repair_breaks=False)
    p, details = scorer.score_rounds(
        turntable.database_path, None, by_id, inliers, first=([view], 0.0)
    )
    (found,) = details["rounds"][-1]["misplaced_images"]
    assert found["image_id"] == int(view.image_ids[moved])
    # Its pairs keep step 7's verdict exactly (the round's own scores, before step 8).
    step7, _ = scorer.score_models([view], by_id, inliers)
    assert {q: p[q] for q in mine} == {q: step7[q] for q in mine}
    fitting = [q for q in mine if true_share[q] >= 0.8 and p[q] >= 0.8]
    assert len(fitting) >= 0.8 * found["pairs_fitting"] > 0
    # Judged on the model that misplaces the image, step 8 would remove most of them.
    shares = scorer.contradicted([view], [x for x in by_id if x[0] in fitting], inliers)
    assert sum(v < scorer.contradicted_share for v in shares.values()) >= len(fitting) / 2


def test_the_evidence_line_counts_the_images_explained_better_elsewhere_and_the_pairs_inside():
    from xdg_filter.scorers.conflict import looked_at

    rounds = [
        {"models": 1, "splits": [], "misplaced_images": [{"image_id": 4}]},
        {"models": 1, "splits": [], "misplaced_images": []},
    ]
    details = {
        "rounds": rounds,
        "mapping_seconds": 7.0,
        "pairs_judged": 9,
        "pairs_not_judged_kept": 1,
    }
    assert "1 image(s) explained better elsewhere" in looked_at(details, 10)
    assert "came back" not in looked_at(details, 10)
    rounds[1]["restored"] = 2
    assert "elsewhere (2 set-aside pair(s) fit there and came back)" in looked_at(details, 10)
    del rounds[1]["restored"]
    assert "contradicts" not in looked_at(details, 10)
    details["contradicted"] = 3
    assert "3 pair(s) the last model contradicts" in looked_at(details, 10)
    del details["contradicted"]
    rounds[0]["misplaced_images"] = []
    assert "elsewhere" not in looked_at(details, 10)
    assert "inside" not in looked_at(details, 10)
    rounds[0]["splits"] = [{"images": [5, 5], "conflict": 0.9, "pairs_across": 4}]
    rounds[0]["contradicted_inside"] = 2
    assert "1 split(s) cut (2 pair(s) inside their sides contradicted)" in looked_at(details, 10)
    assert "capture order" not in looked_at(details, 10)
    rounds[1]["splits"] = [{"images": [3, 3], "conflict": 0.6, "source": "capture order"}]
    assert "2 split(s) cut, 1 of them along the capture order of the names (2 pair(s)" in (
        looked_at(details, 10)
    )
    assert "2 mapping(s) of a private copy" in looked_at(details, 10)  # one per round
    assert "refuted" not in looked_at(details, 10)
    details["mappings"] = 4  # a round mapped again after a refuted split
    details["refuted_splits"] = [{"images": [3, 3], "conflict": 0.4, "after": 0.9}]
    line = looked_at(details, 10)
    assert "4 mapping(s) of a private copy" in line
    assert "; 1 split(s) refuted by the mapping after them and undone" in line
    assert "join a group" not in line
    rounds[0]["rejoined"] = 1  # inside a side (step 5), and in step 8
    details["rejoined"] = 2
    assert looked_at(details, 10).endswith(
        "; 3 contradicted pair(s) kept that alone join a group of images"
    )


def test_a_write_to_the_users_database_between_two_copies_is_refused(synthetic, tmp_path):
    """A round that brings set-aside pairs back copies the user's database again: when
    another process wrote to it since the first copy (its file, or its write-ahead log), the
    scorer refuses (exit 14: the database changed) rather than score two states."""
    from xdg_filter.colmap.sqlite_files import check_database_unchanged, database_stamp
    from xdg_filter.errors import DatabaseChanged, ExitCode

    doing = "the conflict scorer mapped its private copies"
    database = tmp_path / "database.db"
    shutil.copy(synthetic.database, database)
    stamp = database_stamp(database)
    check_database_unchanged(database, stamp, doing)  # nothing wrote: nothing to say
    conn = sqlite3.connect(database)
    conn.execute("PRAGMA journal_mode=WAL")
    conn.close()
    stamp = database_stamp(database)
    conn = sqlite3.connect(database)  # another tool's write, still in the -wal file
    try:
        conn.execute("PRAGMA wal_autocheckpoint=0")
        conn.execute("CREATE TABLE another_tool (x INTEGER)")
        conn.commit()
        assert database.with_name(database.name + "-wal").stat().st_size > 0
        with pytest.raises(DatabaseChanged, match="another process wrote to the database"):
            check_database_unchanged(database, stamp, doing)
    finally:
        conn.close()
    assert DatabaseChanged.code == ExitCode.DATABASE_CHANGED


class _Rounds(ConflictScorer):
    """The conflict scorer whose first round removes ``removed`` and whose second round finds
    ``restored`` of them to be true pairs after all, as step 7 does for an image at its twin's
    place (the real steps run too, and find nothing on the synthetic scene). Each round records
    the pairs it was given alive and set aside, and the inliers that the ``removed`` pairs
    still have in the private copy it mapped (``scratch``: where the scorer's temporary folders
    go). ``meddle``: called in the second round, as another process."""

    def __init__(self, removed, restored, scratch, meddle=None):
        super().__init__(max_rounds=3)
        self.removed, self.restored, self.meddle, self.seen = removed, restored, meddle, []
        self.scratch = scratch

    def score_models(self, models, pairs, inliers, set_aside_pairs=()):
        p, found = super().score_models(models, pairs, inliers, set_aside_pairs)
        (copy,) = self.scratch.glob("xdg-conflict-*/database.db")
        with ColmapDatabase.open(copy, writable=False) as db:
            in_copy = {
                r.pair_id: len(r.inlier_matches)
                for r in db.iter_two_view_geometries()
                if r.pair_id in self.removed
            }
        self.seen.append(([x[0] for x in pairs], [x[0] for x in set_aside_pairs], in_copy))
        if len(self.seen) == 1:
            p.update({pid: 0.1 for pid in self.removed})
        elif len(self.seen) == 2:
            found["restored_pair_ids"] = list(self.restored)
            if self.meddle is not None:
                self.meddle()
        return p, found


def _three_true_pairs(synthetic) -> list[int]:
    """Three pairs inside copy A with the most inliers."""
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        names = db.image_names()
        rows = [
            (len(r.inlier_matches), r.pair_id)
            for r in db.iter_two_view_geometries()
            if all(names[i].startswith("A_") for i in pair_id_to_image_pair(r.pair_id))
        ]
    return [pid for _, pid in sorted(rows, reverse=True)[:3]]


@pytest.fixture
def scratch(tmp_path, monkeypatch):
    """The scorer's temporary folders, in a folder of this test's own."""
    folder = tmp_path / "scratch"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder


def test_a_restored_pair_is_mapped_again_from_a_fresh_copy_and_the_others_stay_aside(
    synthetic, scratch
):
    """Step 6's restore path through whole rounds (real mappings of private copies): round 1
    sets three true pairs aside, round 2 brings one back, so round 3 maps a fresh copy of the
    user's database with only the other two set aside; the restored pair ends kept, the others
    removed. The user's file is only read, and no temporary folder is left."""
    digest = hashlib.sha256(synthetic.database.read_bytes()).hexdigest()
    removed = _three_true_pairs(synthetic)
    inputs = _inputs(synthetic.database)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(synthetic.database)
    scorer = _Rounds(removed, removed[:1], scratch)
    p, details = scorer.score_rounds(synthetic.database, None, pairs, inliers)
    assert [r["restored"] for r in details["rounds"]] == [0, 1, 0]
    (_, aside1, copy1), (_, aside2, copy2), (alive3, aside3, copy3) = scorer.seen
    full = {pid: len(inliers[pid]) for pid in removed}
    assert aside1 == [] and copy1 == full  # round 1 mapped the copy as the user's file is
    assert sorted(aside2) == sorted(removed)
    assert all(copy2.get(pid, 0) == 0 for pid in removed)  # set aside in the copy round 2 mapped
    assert sorted(aside3) == sorted(removed[1:]) and removed[0] in alive3
    assert copy3[removed[0]] == full[removed[0]]  # a fresh copy: alive again
    assert all(copy3.get(pid, 0) == 0 for pid in removed[1:])  # and the others set aside there
    assert p[removed[0]] == 1.0 and all(p[pid] < 0.8 for pid in removed[1:])
    assert hashlib.sha256(synthetic.database.read_bytes()).hexdigest() == digest
    assert list(scratch.iterdir()) == []


def _another_tool_writes(database) -> None:
    """Another process writes to the user's database: a table of its own."""
    conn = sqlite3.connect(database)
    try:
        conn.execute("CREATE TABLE another_tool (x INTEGER)")
        conn.commit()
    finally:
        conn.close()


class _Refuted(ConflictScorer):
    """The conflict scorer whose first round takes a split (bound 0.3) that removes
    ``first_removed``; the mapping after it refutes it (step 6's check, here by fiat: the real
    check is tested on the turntable); judged again with the bar at 0.3, the first model gives
    a stronger split (0.6) that removes ``then_removed`` instead, which the next mapping
    confirms. Each call records the pairs it was given set aside, whether the model is the
    first one, the bar, and the inliers the removed pairs still have in the private copy."""

    def __init__(self, first_removed, then_removed, scratch):
        super().__init__(max_rounds=3)
        self.first_removed, self.then_removed, self.scratch = first_removed, then_removed, scratch
        self.seen, self.checked, self.first_models = [], [], None

    def in_copy(self) -> dict:
        (copy,) = self.scratch.glob("xdg-conflict-*/database.db")
        watched = set(self.first_removed) | set(self.then_removed)
        with ColmapDatabase.open(copy, writable=False) as db:
            return {
                r.pair_id: len(r.inlier_matches)
                for r in db.iter_two_view_geometries()
                if r.pair_id in watched
            }

    def score_models(self, models, pairs, inliers, set_aside_pairs=()):
        p, found = super().score_models(models, pairs, inliers, set_aside_pairs)
        if self.first_models is None:
            self.first_models = models
        first = models is self.first_models
        self.seen.append(([x[0] for x in set_aside_pairs], first, self._bar, self.in_copy()))
        if first and self._bar < 0.3:
            p.update({pid: 0.1 for pid in self.first_removed})
            found["taken_groups"] = [(0.3, [1, 2], [3, 4], 0.4)]
        elif first and self._bar < 0.6:
            p.update({pid: 0.1 for pid in self.then_removed})
            found["taken_groups"] = [(0.6, [1, 2], [5, 6], 0.7)]
        return p, found

    def refuted_splits(self, views, pairs, inliers, taken):
        self.checked.append(([t[0] for t in taken], views is self.first_models, self.in_copy()))
        return [
            (measure, {"images": [2, 2], "conflict": conflict, "after": 0.9})
            for measure, _, _, conflict in taken
            if measure < 0.5
        ]


def test_a_refuted_split_is_undone_and_its_round_judged_again_from_a_fresh_copy(synthetic, scratch):
    """Step 6's check through whole rounds (real mappings of private copies): the split of
    round 1 is refuted by round 2's mapping, so round 1's model is judged again from round 1's
    state with the bar at the refuted split's bound; the stronger split it then takes is
    mapped from a fresh copy of the user's database, where the first split's pairs are alive
    again and the new one's set aside; the next mapping confirms it and the rounds end. The
    first split's pairs end kept, the user's file only read, no temporary folder left."""
    digest = hashlib.sha256(synthetic.database.read_bytes()).hexdigest()
    three = _three_true_pairs(synthetic)
    first_removed, then_removed = three[:2], three[2:]
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in _inputs(synthetic.database).candidates]
    inliers = _all_inliers(synthetic.database)
    scorer = _Refuted(first_removed, then_removed, scratch)
    p, details = scorer.score_rounds(synthetic.database, None, pairs, inliers)
    full = {pid: len(inliers[pid]) for pid in three}
    (aside1, first1, bar1, copy1), (aside2, first2, bar2, _), (aside3, first3, bar3, copy3) = (
        scorer.seen
    )
    assert first1 and aside1 == [] and bar1 == 0.0 and copy1 == full
    # The second mapping, with the split's pairs set aside, checks the split: refuted.
    (measures, on_first, copy_checked), (measures2, on_first2, _) = scorer.checked
    assert measures == [0.3] and not on_first
    assert all(copy_checked.get(pid, 0) == 0 for pid in first_removed)
    # Round 1's model judged again from round 1's state (nothing set aside), the bar at 0.3.
    assert first2 and aside2 == [] and bar2 == 0.3
    # A fresh copy: the refuted split's pairs alive again, the new split's set aside.
    assert not first3 and sorted(aside3) == sorted(then_removed) and bar3 == 0.3
    assert all(copy3[pid] == full[pid] for pid in first_removed)
    assert all(copy3.get(pid, 0) == 0 for pid in then_removed)
    assert measures2 == [0.6] and not on_first2  # checked, confirmed
    assert details["mappings"] == 3
    assert [r["removed"] for r in details["rounds"]] == [1, 0]  # the refuted round is gone
    assert details["refuted_splits"] == [{"images": [2, 2], "conflict": 0.4, "after": 0.9}]
    assert scorer._bar == 0.0  # the run's bar does not outlive it (a later score_models call)
    assert all(p[pid] == 1.0 for pid in first_removed)
    assert all(p[pid] < 0.8 for pid in then_removed)
    assert hashlib.sha256(synthetic.database.read_bytes()).hexdigest() == digest
    assert list(scratch.iterdir()) == []


def test_a_write_to_the_users_database_before_a_roll_backs_fresh_copy_stops_the_rounds(
    synthetic, scratch
):
    """A refuted split's round maps a fresh copy of the user's database (step 6): another
    process's write since the first copy (here while the split is checked) stops the scorer
    with DatabaseChanged before that copy is mapped; the user's rows unchanged, no temporary
    folder left, and the bar the refutation raised does not outlive the failed run."""
    from xdg_filter.errors import DatabaseChanged

    class Meddling(_Refuted):
        def refuted_splits(self, views, pairs, inliers, taken):
            _another_tool_writes(synthetic.database)
            return super().refuted_splits(views, pairs, inliers, taken)

    before = row_hashes(synthetic.database)
    three = _three_true_pairs(synthetic)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in _inputs(synthetic.database).candidates]
    scorer = Meddling(three[:2], three[2:], scratch)
    with pytest.raises(DatabaseChanged, match="another process wrote to the database"):
        scorer.score_rounds(synthetic.database, None, pairs, _all_inliers(synthetic.database))
    assert len(scorer.checked) == 1 and len(scorer.seen) == 2  # re-judged, not mapped again
    assert scorer._bar == 0.0  # the bar the refuted split raised ends with the run
    assert row_hashes(synthetic.database) == before
    assert list(scratch.iterdir()) == []


def test_without_verify_splits_no_split_is_checked_and_none_undone(synthetic, scratch):
    """``verify_splits=False``: the same scorer keeps round 1's split; two mappings."""
    three = _three_true_pairs(synthetic)
    first_removed, then_removed = three[:2], three[2:]
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in _inputs(synthetic.database).candidates]
    scorer = _Refuted(first_removed, then_removed, scratch)
    scorer.verify_splits = None
    p, details = scorer.score_rounds(
        synthetic.database, None, pairs, _all_inliers(synthetic.database)
    )
    assert details["refuted_splits"] == [] and details["mappings"] == 2
    assert all(p[pid] < 0.8 for pid in first_removed)
    assert all(p[pid] == 1.0 for pid in then_removed)


def test_a_write_to_the_users_database_before_the_fresh_copy_stops_the_rounds(synthetic, scratch):
    """The fresh copy of a round that restores pairs must be the state first copied: another
    process's write since (here in the second round) stops the scorer with DatabaseChanged
    (exit 14) before a third mapping; the other tool's table is all that changed."""
    from xdg_filter.errors import DatabaseChanged

    def another_tool():
        _another_tool_writes(synthetic.database)

    before = row_hashes(synthetic.database)
    removed = _three_true_pairs(synthetic)
    inputs = _inputs(synthetic.database)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    scorer = _Rounds(removed, removed[:1], scratch, meddle=another_tool)
    with pytest.raises(DatabaseChanged, match="another process wrote to the database"):
        scorer.score_rounds(synthetic.database, None, pairs, _all_inliers(synthetic.database))
    assert len(scorer.seen) == 2  # no third mapping
    assert row_hashes(synthetic.database) == before
    conn = sqlite3.connect(synthetic.database)
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    finally:
        conn.close()
    assert "another_tool" in tables
    assert list(scratch.iterdir()) == []


class _OneImageContradicted(ConflictScorer):
    """A scorer whose last model (step 8) explains ``share`` of the inliers of every pair of
    one image (a little more for a pair with more inliers), under a contradicted share of
    0.75: each goes."""

    def __init__(self, share: float, **settings):
        super().__init__(contradicted_share=0.75, **settings)
        self.share = share

    def contradicted(self, views, pairs, inliers):
        shares = super().contradicted(views, pairs, inliers)
        view = max(views, key=lambda v: v.num_images)
        incident = [pid for pid, a, b in pairs_inside(view, pairs) if 0 in (a, b)]
        self.cut = {pid: self.share + len(inliers[pid]) / 1e5 for pid in incident}
        return {**shares, **self.cut}


@pytest.mark.parametrize(("share", "rejoin"), [(0.6, True), (0.6, False), (0.3, True)])
def test_step_8_keeps_the_one_pair_that_alone_would_join_an_image_it_contradicts(
    synthetic, share, rejoin
):
    """Step 8 told that the last model explains 60 % of the inliers of every pair of one image
    (below a contradicted share of 0.75): with the guard the pair whose inliers the model
    explains most stays (the image is still joined to the rest through it) and the evidence
    says so; without it every one goes; told 30 % (the model contradicts most of them),
    every one goes with the guard too."""
    inputs = _inputs(synthetic.database)
    pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
    inliers = _all_inliers(synthetic.database)
    scorer = _OneImageContradicted(share, rejoin=rejoin)
    p, details = scorer.score_rounds(synthetic.database, None, pairs, inliers)
    cut = scorer.cut
    assert len(cut) >= 2
    kept = {pid for pid in cut if p[pid] >= 0.8}
    if rejoin and share >= 0.5:
        assert kept == {max(cut, key=lambda pid: cut[pid] * len(inliers[pid]))}
        assert details["rejoined"] == 1
    else:
        assert kept == set() and details["rejoined"] == 0
    assert details["contradicted"] >= len(cut) - len(kept)


def test_a_negative_number_of_retries_is_refused():
    with pytest.raises(ValueError, match="max_retries must be >= 0"):
        ConflictScorer(max_retries=-1)


def test_a_relocalise_ratio_of_one_or_less_is_refused():
    with pytest.raises(ValueError, match="relocalise_ratio must be > 1"):
        ConflictScorer(relocalise_ratio=1.0)
    assert ConflictScorer(relocalise_ratio=None).relocalise_ratio is None


def test_step_8_settings_out_of_range_are_refused():
    with pytest.raises(ValueError, match="transfer_error must be > 0"):
        ConflictScorer(transfer_error=0.0)
    with pytest.raises(ValueError, match="contradicted_share must be in"):
        ConflictScorer(contradicted_share=0.0)
    with pytest.raises(ValueError, match="contradicted_share must be in"):
        ConflictScorer(contradicted_share=1.5)
    assert ConflictScorer(transfer_error=None).transfer_error is None


def test_the_scores_are_the_same_on_every_run_and_the_threads_are_reported(demo_scene, tmp_path):
    """One mapping thread (the default): two runs in two processes give byte-identical scores.
    (pycolmap's multi-threaded mapper does not: on a duplicates scene three runs with two
    threads gave three different score sets, measured.) The JSON says how many threads mapped."""
    import json

    from helpers.clirun import xdg_process

    runs = []
    for k in range(2):
        out = tmp_path / f"scores{k}.tsv"
        run = xdg_process(
            demo_scene.database_path,
            *("--images", demo_scene.image_path, "--scorer", "conflict", "--dry-run"),
            *("--scores-out", out, "--json", "-q"),
            timeout=300,
        )
        assert run.returncode == 0, run.stderr[-2000:]
        runs.append((out.read_bytes(), json.loads(run.stdout)))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1]["scorer_details"]["mapping_threads"] == 1


def test_zero_scorer_threads_are_refused_with_a_usage_error(synthetic):
    from helpers.clirun import xdg_process

    run = xdg_process(synthetic.database, "--scorer", "conflict", "--scorer-threads", "0")
    assert run.returncode == 2
    assert "use 1, more, or -1 for all cores" in run.stderr


@pytest.mark.parametrize("scorer", ["geometric", "xdg", "file"])
def test_scorer_threads_for_a_scorer_that_maps_nothing_are_refused(synthetic, scorer, tmp_path):
    """Silently ignored, the option would promise a speed-up (or a reproducibility trade) that
    never happens; a usage error (exit 2) says which scorers map."""
    from helpers.clirun import xdg

    before = synthetic.database.read_bytes()
    scores = tmp_path / "s.tsv"
    scores.write_text("")
    extra = ("--scores", scores) if scorer == "file" else ()
    run = xdg(synthetic.database, "--scorer", scorer, "--scorer-threads", "2", *extra)
    assert run.exit_code == 2, run.stderr
    assert f"--scorer {scorer} maps nothing" in run.stderr
    assert "--scorer conflict, or auto without weights" in run.stderr
    # Score files alone (auto reads them) map nothing either.
    run = xdg(synthetic.database, "--scores", scores, "--scorer-threads", "-1")
    assert run.exit_code == 2 and "--scorer file maps nothing" in run.stderr
    # The conflict scorer given score files is refused for those, not for its threads.
    run = xdg(
        synthetic.database, "--scorer", "conflict", "--scores", scores, "--scorer-threads", "2"
    )
    assert run.exit_code == 9 and "only read by --scorer file (not conflict)" in run.stderr
    assert synthetic.database.read_bytes() == before


def test_the_scorer_threads_reach_the_conflict_and_the_weight_free_scorer():
    from xdg_filter.scorers.weight_free import WeightFreeScorer

    options = ScorerOptions(scorer_threads=-1)
    assert make_scorer("conflict", options).num_threads == -1
    assert ConflictScorer().num_threads == 1 and WeightFreeScorer().num_threads == 1
    for wrong in (0, -2):
        with pytest.raises(ValueError, match="num_threads must be -1"):
            ConflictScorer(num_threads=wrong)


def _stretch_moved(turntable, rec, first: int, count: int):
    """The turntable's correct model with ``count`` photos taken one after the other (from
    place ``first`` of the capture order) moved to their twin's place, as a fold leaves a
    stretch at one end of its side; the view's edges and inlier matches of the true pairs,
    their inlier counts, the capture order and the moved rows."""
    view, pairs, inliers = _view_and_pairs(turntable, rec)
    doppelgangers = set(turntable.doppelganger_pair_ids)
    true_pairs = [x for x in pairs if x[0] not in doppelgangers]
    order = capture_order(list(view.names))
    moved = order[first : first + count]
    _to_twins_place(turntable, rec, view, moved.tolist())
    edges = np.array([(a, b) for _, a, b in true_pairs], dtype=np.int64)
    matches = [inliers[pid] for pid, _, _ in true_pairs]
    counts = np.array([len(m) for m in matches], dtype=np.float64)
    return view, edges, matches, counts, order, moved, true_pairs


def _half(order, start: int, length: int):
    """A split of the capture order: ``length`` photos from place ``start`` against the rest."""
    group = np.sort(np.roll(order, -start)[:length])
    return Split(group, np.setdiff1d(order, group), 0.9, 10, {}, "camera graph", 0.8, 0, 20.0)


def test_a_stretch_between_two_strong_breaks_inside_a_side_is_split_from_the_rest_of_it(
    turntable, turntable_known
):
    """Step 4's stretch (``break_inliers``): three photos taken one after the other, moved to
    their twin's place inside one side of a taken split, break the capture order at both ends
    (hundreds of true inliers the model carries none of): the stretch is split from the rest of
    that side, a split step 6 does not check. Nothing when the rule is off, when the stretch is
    not inside one side (a break on the split's seam), or when no split was taken."""
    view, edges, matches, counts, order, moved, _ = _stretch_moved(turntable, turntable_known, 5, 3)
    side = _half(order, 0, 16)  # places 0-15 of the capture order: the stretch (5-7) inside
    scorer = ConflictScorer()  # break_inliers 100, the default
    assert scorer.break_inliers == 100
    (split,) = scorer.break_splits(view, edges, matches, counts, [side])
    assert sorted(split.group.tolist()) == sorted(moved.tolist())
    assert sorted(split.other.tolist()) == sorted(set(side.group.tolist()) - set(moved.tolist()))
    assert split.source == "capture breaks" and split.depth == 1
    off = ConflictScorer(break_inliers=None)
    assert off.break_splits(view, edges, matches, counts, [side]) == []
    assert scorer.break_splits(view, edges, matches, counts, []) == []  # nothing taken
    seam = _half(order, 6, 16)  # the split's seam between places 5 and 6: inside the stretch
    assert scorer.break_splits(view, edges, matches, counts, [seam]) == []
    strict = ConflictScorer(break_inliers=100_000)  # no pair is that strong
    assert strict.break_splits(view, edges, matches, counts, [side]) == []


class _OneSideTaken(ConflictScorer):
    """The conflict scorer told that the search took ``split`` (the rest of step 4 as usual)."""

    def __init__(self, split, **settings):
        super().__init__(**settings)
        self.split = split

    def find_splits(self, view, edges, weight, rows, depth, used, strength=None):
        return [self.split] if depth == 0 else []


@pytest.mark.parametrize("break_inliers", [100, None])
def test_the_breaks_of_a_stretch_split_stay_where_step_5_removed_them(
    turntable, turntable_known, break_inliers
):
    """Step 5 removes a pair inside a side whose inliers the model contradicts: the two breaks
    of a misplaced stretch, the strongest true pairs that could bring it back. With the stretch
    split they lie across it, where the rule of step 5 keeps a pair whose inliers the model did
    not fuse: both stay (and the JSON says where the split came from); without it both go.
    (Step 7, which would move each of these images back alone, is off: a fold's stretch is
    held where it is by its other pairs.)"""
    view, _, _, _, order, _, true_pairs = _stretch_moved(turntable, turntable_known, 5, 3)
    inliers = _all_inliers(turntable.database_path)
    pairs = [(pid, int(view.image_ids[a]), int(view.image_ids[b])) for pid, a, b in true_pairs]
    scorer = _OneSideTaken(
        _half(order, 0, 16), break_inliers=break_inliers, verify_splits="all", relocalise_ratio=None
    )
    p, details = scorer.score_models([view], pairs, inliers)
    position = {int(r): k for k, r in enumerate(order.tolist())}
    breaks = [pid for pid, a, b in true_pairs if {position[a], position[b]} in ({4, 5}, {7, 8})]
    assert len(breaks) == 2
    sources = [s["source"] for s in details["splits"]]
    if break_inliers is None:
        assert all(p[pid] < 0.8 for pid in breaks) and "capture breaks" not in sources
    else:
        assert all(p[pid] >= 0.8 for pid in breaks) and "capture breaks" in sources
    assert len(details["taken_groups"]) == 1  # step 6 checks the searched split, not the stretch


def test_the_breaks_the_last_model_leaves_are_listed_over_every_pair_and_none_in_a_correct_one(
    turntable, turntable_known
):
    """Step 9 (a warning only): in the turntable's correct model with a stretch of three photos
    moved to their twin's place, the two strong pairs of photos taken one after the other at
    its ends are breaks the model leaves: listed by name in capture order, largest first, the
    pairs an earlier round set aside as well (the scorer passes it every candidate pair).
    The correct model itself leaves none; nor does the scorer with the rule off, or a view
    without names (no capture order)."""
    view, _, _, _, order, _, true_pairs = _stretch_moved(turntable, turntable_known, 5, 3)
    inliers = _all_inliers(turntable.database_path)
    pairs = [(pid, int(view.image_ids[a]), int(view.image_ids[b])) for pid, a, b in true_pairs]
    position = {int(r): k for k, r in enumerate(order.tolist())}
    ends = {pid for pid, a, b in true_pairs if {position[a], position[b]} in ({4, 5}, {7, 8})}
    left = ConflictScorer().breaks_left([view], pairs, inliers)
    assert {b["pair_id"] for b in left} == ends
    names = [view.names[int(r)] for r in order]
    for b in left:
        assert names.index(b["image2"]) == names.index(b["image1"]) + 1
        assert b["inliers"] == len(inliers[b["pair_id"]]) >= 100 and b["carried"] < 0.3
    assert [b["inliers"] for b in left] == sorted((b["inliers"] for b in left), reverse=True)
    correct = ModelView.from_reconstruction(turntable_known)
    everything = [
        (c.pair_id, c.image_id1, c.image_id2) for c in _inputs(turntable.database_path).candidates
    ]
    assert ConflictScorer().breaks_left([correct], everything, inliers) == []
    assert ConflictScorer(break_inliers=None).breaks_left([view], pairs, inliers) == []
    # Named as a camera numbers them, unpadded, the break 4 | 5 now IMG_9 | IMG_10: still in
    # capture order.
    view.names = tuple(f"IMG_{position[r] + 5}.jpg" for r in range(view.num_images))
    renamed = ConflictScorer().breaks_left([view], pairs, inliers)
    assert ("IMG_9.jpg", "IMG_10.jpg") in [(b["image1"], b["image2"]) for b in renamed]
    assert [(b["image1"], b["image2"]) for b in renamed] == [
        (f"IMG_{names.index(b['image1']) + 5}.jpg", f"IMG_{names.index(b['image2']) + 5}.jpg")
        for b in left
    ]
    view.names = None
    assert ConflictScorer().breaks_left([view], pairs, inliers) == []


class _LeavesBreaks(ConflictScorer):
    """The conflict scorer whose last model leaves ``count`` breaks (step 9 as given)."""

    def __init__(self, count: int):
        super().__init__(repair_breaks=False)  # step 9 alone: step 10 would act on them
        self.count = count

    def breaks_left(self, views, pairs, inliers):
        return [
            {
                "image1": f"IMG_{k}.jpg",
                "image2": f"IMG_{k + 1}.jpg",
                "pair_id": k,
                "inliers": 400 - k,
                "carried": 0.05,
            }
            for k in range(self.count)
        ]


@pytest.mark.parametrize("count", [0, 1, 5])
def test_the_breaks_the_last_model_leaves_are_a_warning_and_in_the_details(synthetic, count):
    """What step 9 finds reaches the summary as one warning naming the first three pairs (the
    rest counted, in the JSON) and the JSON's scorer details; no p changes."""
    plain = ConflictScorer().score(_inputs(synthetic.database))
    scorer = _LeavesBreaks(count)
    scores = scorer.score(_inputs(synthetic.database))
    assert scores.p_match == plain.p_match
    assert len(scorer.details["breaks_left"]) == count
    said = [w for w in scores.warnings if "still puts apart" in w]
    if count == 0:
        assert said == []
        return
    (warning,) = said
    assert f"{count} pair(s) of photos taken one after the other" in warning
    assert "IMG_0.jpg | IMG_1.jpg (400 inliers, 0.05 carried)" in warning
    assert "IMG_4.jpg" not in warning  # the fourth pair on: counted, not named
    assert ("and 2 more" in warning) == (count == 5)
    assert warning == breaks_left_warning(scorer.details["breaks_left"])


def _moved_stretch_state(turntable, turntable_known):
    """The turntable's correct model with photos 5-7 of the capture order moved to their
    twin's place, every candidate pair of the scene, p as a round leaves it (the doppelganger
    pairs removed, the rest kept) and the moved rows and their places."""
    view, _, _, _, order, moved, _ = _stretch_moved(turntable, turntable_known, 5, 3)
    inliers = _all_inliers(turntable.database_path)
    pairs = [
        (c.pair_id, c.image_id1, c.image_id2) for c in _inputs(turntable.database_path).candidates
    ]
    doppelgangers = set(turntable.doppelganger_pair_ids)
    p = {pid: 0.0 if pid in doppelgangers else 1.0 for pid, _, _ in pairs}
    return view, pairs, inliers, p, order, moved


def test_the_stretch_beside_a_break_is_a_candidate_and_its_end_pairs_stay(
    turntable, turntable_known
):
    """Step 10's candidates: the moved stretch lies between two breaks, each a seam, so it is
    a candidate (from either break), every candidate holds fewer than half the images, and
    the correct model, with no break, has none (nor the rule off). Its attempt sets aside
    every pair between it and the rest but the two of photos taken one after the other at its
    ends."""
    view, pairs, inliers, p, order, moved = _moved_stretch_state(turntable, turntable_known)
    scorer = ConflictScorer(repair_breaks=True)
    found = scorer.repair_stretches(view, pairs, inliers, p)
    assert any(sorted(f.tolist()) == sorted(moved.tolist()) for f in found)
    assert all(1 <= len(f) < view.num_images / 2 for f in found)
    correct = ModelView.from_reconstruction(turntable_known)
    assert scorer.repair_stretches(correct, pairs, inliers, p) == []
    off = ConflictScorer(break_inliers=None, repair_breaks=True)
    assert off.repair_stretches(view, pairs, inliers, p) == []
    names, cut, ends = stretch_cut(view, np.sort(moved), pairs)
    assert names == [view.names[int(r)] for r in moved]  # in capture order
    position = {int(r): k for k, r in enumerate(order.tolist())}
    row = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    for pid, a, b in pairs:
        if a not in row or b not in row or (row[a] in moved.tolist()) == (row[b] in moved.tolist()):
            assert pid not in cut and pid not in ends
            continue
        step = abs(position[row[a]] - position[row[b]])
        assert (pid in ends) == (step in (1, view.num_images - 1)) and (pid in cut) != (pid in ends)
    assert len(ends) == 2


def _stamped_copy(turntable, tmp_path):
    from xdg_filter.colmap.mapping import copy_database
    from xdg_filter.colmap.sqlite_files import database_stamp

    database = tmp_path / "database.db"
    copy_database(turntable.database_path, database)
    return database, database_stamp(database)


@pytest.mark.slow
def test_a_mapping_without_the_pairs_that_hold_the_stretch_is_taken_when_it_carries_more(
    turntable, turntable_known, tmp_path
):
    """Step 10 on real mappings: with the stretch's pairs to the rest set aside but its two end
    pairs (both breaks), pycolmap maps it at its place, the two breaks are gone, the model
    carries more of the consecutive photos' inliers, and the attempt is taken: its cut pairs
    get p = 0, its end pairs p = 1, and the models it returns leave no break (so step 10
    maps no round more). The user's database is only read."""
    view, pairs, inliers, p, _, moved = _moved_stretch_state(turntable, turntable_known)
    database, stamp = _stamped_copy(turntable, tmp_path)
    digest = hashlib.sha256(database.read_bytes()).hexdigest()
    scorer = ConflictScorer(repair_breaks=True)
    details = {"breaks_left": scorer.breaks_left([view], pairs, inliers)}
    details.update(mapping_seconds=0.0, mappings=1)
    assert len(details["breaks_left"]) == 2
    after = scorer.repair_rounds(
        database, turntable.image_path, pairs, inliers, p, [view], stamp, details
    )
    assert after[0] is not view and scorer.breaks_left(after, pairs, inliers) == []
    assert details["breaks_left"] == [] and len(details["break_repair"]["rounds"]) == 1
    record = details["break_repair"]["rounds"][0]  # no break left: no round more
    taken = record["attempts"][record["taken"]]
    assert taken["breaks_left"] == 0 and taken["models"] == 1 and taken["registered"] == 32
    assert taken["carried"] > record["carried_before"]
    assert taken["carried"] == max(a["carried"] for a in record["attempts"])
    _, cut, ends = stretch_cut(view, np.sort(moved), pairs)
    was, now, cut_inliers = taken["cut_carried"]  # of the pairs it cut: it carries less
    assert cut_inliers > 0 and now < was
    if taken["images"][2] == len(moved):  # the moved stretch itself (another may do as well)
        assert taken["ends_kept"] == len(ends) == 2  # both ends are breaks: both stay
        assert all(p[pid] == 0.0 for pid in cut) and all(p[pid] == 1.0 for pid in ends)
    assert details["mappings"] == 1 + len(record["attempts"])
    assert hashlib.sha256(database.read_bytes()).hexdigest() == digest
    assert "stretch(es) beside a break mapped again" in _evidence(details)


def _evidence(details: dict) -> str:
    from xdg_filter.scorers.conflict import looked_at

    rounds = [{"models": 1, "splits": []}]
    return looked_at(
        {**details, "rounds": rounds, "pairs_judged": 0, "pairs_not_judged_kept": 0}, 0
    )


def _repair(*rounds) -> dict:
    """Step 10's record of ``rounds``: (attempts, the one taken or None) each."""
    return {
        "mapping_seconds": 3.0,
        "mappings": 2,
        "break_repair": {
            "margin": 70.0,
            "rounds": [
                {"carried_before": 0.0, "attempts": attempts, "taken": taken}
                for attempts, taken in rounds
            ],
        },
    }


def test_the_evidence_line_names_step_10_only_where_it_mapped_a_stretch():
    """A break with no stretch to map again (each as long as half the model, or no seam
    beside it) leaves step 10's record empty: the evidence line does not speak of it; the
    attempts mapped, and those taken, are counted, with their rounds where there are more
    than one."""
    assert "beside a break" not in _evidence(_repair(([], None)))
    attempt = {"pairs_cut": 9, "breaks_left": 0, "models": 1, "registered": 32}
    tried = _evidence(_repair(([attempt], None)))
    assert "1 stretch(es) beside a break mapped again" in tried and "taken" not in tried
    assert "rounds" not in tried
    taken = _evidence(_repair(([attempt], 0)))
    assert "1 taken (9 pairs cut)" in taken and "rounds" not in taken
    other = attempt | {"pairs_cut": 12}
    twice = _evidence(_repair(([attempt, attempt], 1), ([other], 0), ([attempt], None)))
    assert "4 stretch(es) beside a break mapped again" in twice
    assert "in 3 rounds, 2 taken (9 + 12 pairs cut)" in twice


class _RepairRounds(ConflictScorer):
    """The conflict scorer whose step-10 rounds (:meth:`ConflictScorer.repaired`) follow
    ``plan``: (attempts, taken or not, breaks its models leave) each; it records the budget
    each round was given, the models each started from and what it was told they carry."""

    def __init__(self, plan):
        super().__init__(repair_breaks=True)  # max_retries 8
        self.plan, self.budgets, self.starts, self.told = list(plan), [], [], []

    def repaired(
        self, database, images, pairs, inliers, p, views, stamp, details, budget=None, carried=None
    ):
        self.budgets.append(budget)
        self.starts.append(views)
        self.told.append(carried)
        attempts, taken, left = self.plan.pop(0)
        done = {"carried_before": 0.0, "attempts": [{}] * min(attempts, budget), "taken": None}
        if not taken:
            return None, done
        number = len(self.budgets)
        return ([f"models of round {number}"], left, 1000.0 * number), done | {"taken": 0}


@pytest.mark.parametrize(
    "plan, budgets, recorded, last",
    [
        # one taken, leaving no break: done
        ([(3, True, [])], [8], [3], 1),
        # one taken that leaves a break: a round more from its models, which takes none
        ([(3, True, ["a break"]), (2, False, None)], [8, 5], [3, 2], 1),
        # ... or finds no stretch to map: that round is not recorded
        ([(3, True, ["a break"]), (0, False, None)], [8, 5], [3], 1),
        # two taken, the second leaving no break
        ([(3, True, ["a break"]), (2, True, [])], [8, 5], [3, 2], 2),
        # the attempts of every round count against max_retries (8) together
        ([(3, True, ["a break"]), (9, True, ["a break"])], [8, 5], [3, 5], 2),
        ([(4, True, ["a break"]), (4, True, ["a break"])], [8, 4], [4, 4], 2),
        # none taken in the first round: the models it started from
        ([(3, False, None)], [8], [3], 0),
    ],
)
def test_step_10_maps_again_from_the_models_it_took_while_they_leave_breaks(
    plan, budgets, recorded, last
):
    """Step 10's rounds: each starts from the models the round before took, while those leave
    breaks and attempts are left of ``max_retries``; the last models taken come back (those
    it started from when none is), with their breaks in ``breaks_left`` as the round that
    took them found them."""
    scorer = _RepairRounds(plan)
    details = {"breaks_left": ["a break"]}
    start = ["the last model"]
    views = scorer.repair_rounds(None, None, [], {}, {}, start, None, details)
    assert scorer.budgets == budgets
    models = [start] + [[f"models of round {k}"] for k in range(1, len(budgets) + 1)]
    assert scorer.starts == models[: len(budgets)]  # each round from the one before's
    # ... told what they carry by the round that took them (the first measures its own)
    assert scorer.told == [None] + [1000.0 * k for k in range(1, len(budgets))]
    assert views == models[last]
    rounds = details["break_repair"]["rounds"]
    assert [len(r["attempts"]) for r in rounds] == recorded
    assert details["break_repair"]["margin"] == 70.0
    assert details["breaks_left"] == (["a break"] if last == 0 else plan[last - 1][2])


class _StartsAhead(ConflictScorer):
    """The conflict scorer told that the model step 10 starts from carries ``ahead`` more
    inliers of consecutive photos than it does."""

    def __init__(self, start, ahead: float):
        super().__init__(repair_breaks=True)
        self.start, self.ahead = start, ahead

    def consecutive_carried(self, views, pairs, inliers):
        carried = super().consecutive_carried(views, pairs, inliers)
        return carried + self.ahead if views is self.start else carried


@pytest.mark.slow
def test_no_attempt_is_taken_that_carries_no_more_than_the_model_before(
    turntable, turntable_known, tmp_path
):
    """The same attempts, told that the model they start from carries more of the consecutive
    photos' inliers than any of them: none is taken and p is as it was (each attempt is still
    recorded, each carrying less than the model before)."""
    view, pairs, inliers, p, _, _ = _moved_stretch_state(turntable, turntable_known)
    database, stamp = _stamped_copy(turntable, tmp_path)
    views = [view]
    scorer = _StartsAhead(views, 1e9)
    details = {"breaks_left": scorer.breaks_left(views, pairs, inliers)}
    details.update(mapping_seconds=0.0, mappings=1)
    before = dict(p)
    taken, record = scorer.repaired(
        database, turntable.image_path, pairs, inliers, p, views, stamp, details
    )
    assert taken is None and p == before and record["taken"] is None
    assert record["attempts"] and record["carried_before"] > max(
        a["carried"] for a in record["attempts"]
    )


class _WideMargin(ConflictScorer):
    """The conflict scorer with step 10's margin set to ``margin``."""

    def __init__(self, margin: float):
        super().__init__(repair_breaks=True)
        self.margin = margin

    def repair_margin(self):
        return self.margin


@pytest.mark.slow
def test_no_attempt_is_taken_that_carries_more_by_no_more_than_the_margin(
    turntable, turntable_known, tmp_path
):
    """The attempts of the moved stretch, which carry more than the model before (and are
    taken at the default margin: the test above), with a margin wider than what any of them
    gains: none is taken, p is as it was, step 10's rounds stop after the first and give
    back the model they started from, and the record says the margin."""
    view, pairs, inliers, p, _, _ = _moved_stretch_state(turntable, turntable_known)
    database, stamp = _stamped_copy(turntable, tmp_path)
    scorer = _WideMargin(1e6)
    left = scorer.breaks_left([view], pairs, inliers)
    details = {"breaks_left": left, "mapping_seconds": 0.0, "mappings": 1}
    before, views = dict(p), [view]
    assert (
        scorer.repair_rounds(
            database, turntable.image_path, pairs, inliers, p, views, stamp, details
        )
        is views
    )
    record = details["break_repair"]
    assert p == before and record["margin"] == 1e6 and details["breaks_left"] == left
    assert len(record["rounds"]) == 1 and record["rounds"][0]["taken"] is None
    done = record["rounds"][0]
    gained = max(a["carried"] for a in done["attempts"]) - done["carried_before"]
    assert 0 < gained < 1e6  # taken without the margin


def test_step_10s_margin_is_one_breaks_worth():
    """What an attempt must carry more: ``break_inliers`` x (1 - ``break_share``), the least
    that putting one break right carries more; 0 with breaks off."""
    assert ConflictScorer().repair_margin() == pytest.approx(70.0)
    assert ConflictScorer(break_inliers=150, break_share=0.45).repair_margin() == pytest.approx(
        82.5
    )
    assert ConflictScorer(break_inliers=None).repair_margin() == 0.0


@pytest.mark.parametrize(
    "after, margin, taken",
    [
        ((0, 1, 40, 8071.0), 70.0, True),
        ((2, 1, 40, 8069.0), 70.0, False),  # more, but by less than one break's worth
        ((0, 1, 40, 8070.0), 70.0, False),  # by the margin exactly
        ((0, 1, 40, 8001.0), 0.0, True),
        ((0, 1, 40, 8001.0), -5.0, True),  # (a margin below 0 is none)
        ((0, 1, 40, 7999.0), -5.0, False),
    ],
)
def test_an_attempt_is_taken_only_carrying_more_than_the_margin_more(after, margin, taken):
    assert repairs((2, 1, 40, 8000.0), after, margin) is taken


@pytest.mark.parametrize(
    "after, taken",
    [
        ((0, 1, 40, 9000.0), True),
        ((2, 1, 40, 9000.0), True),  # as many breaks, but it carries more
        ((3, 1, 40, 9000.0), False),  # a break more
        ((0, 1, 40, 8000.0), False),  # it carries as much
        ((0, 1, 40, 7000.0), False),  # it carries less
        ((0, 2, 40, 9000.0), False),  # a model more
        ((0, 1, 33, 9000.0), False),  # a stretch left unregistered (or in a model under 10 images)
        ((0, 1, 41, 9000.0), True),
    ],
)
def test_an_attempt_is_taken_only_carrying_more_with_no_more_breaks_models_or_fewer_images(
    after, taken
):
    assert repairs((2, 1, 40, 8000.0), after) is taken


@pytest.mark.parametrize(
    "cut_carried, taken",
    [
        ((0.0, 0.0, 0), True),  # nothing cut
        ((5951.0, 1264.0, 7367), True),  # duplicates 8: the stretch put right carries less of them
        ((390.0, 448.0, 834), True),  # duplicates 53: a little more (0.07 of them)
        ((100.0, 600.0, 1000), True),  # half of them more: the most
        ((100.0, 601.0, 1000), False),
        ((4779.0, 164442.0, 169806), False),  # duplicates 200 at 1600-px inliers: folded
    ],
)
def test_an_attempt_is_taken_only_carrying_at_most_half_of_what_it_cut_more(cut_carried, taken):
    """Step 10 takes no mapping that explains the pairs it cut much more than the model
    before (``CUT_RETURN``, half their inliers): those include the doppelganger pairs the
    rounds removed, and a mapping that carries them has put the stretch where they hold it
    (session 30: measured on the scenes named)."""
    assert repairs((2, 1, 40, 8000.0), (0, 1, 40, 9000.0), 70.0, cut_carried) is taken


def test_the_inliers_a_model_carries_of_some_pairs(turntable, turntable_known):
    """``ConflictScorer.pairs_carried``: the correct turntable model carries most of its
    true pairs' inliers and few of its doppelganger pairs'; with the photos 5-7 moved to
    their twin's place, it carries more of the doppelganger pairs (those that hold the moved
    photos there). Nothing without the transfer, or of no pair."""
    view, pairs, inliers, _, _, _ = _moved_stretch_state(turntable, turntable_known)
    correct = ModelView.from_reconstruction(turntable_known)
    doppelgangers = set(turntable.doppelganger_pair_ids)
    true_pairs = {pid for pid, _, _ in pairs} - doppelgangers
    scorer = ConflictScorer()

    def total(wanted):
        return sum(len(inliers.get(pid, ())) for pid in wanted)

    assert scorer.pairs_carried([correct], pairs, inliers, true_pairs) > 0.8 * total(true_pairs)
    few = scorer.pairs_carried([correct], pairs, inliers, doppelgangers)
    assert few < 0.2 * total(doppelgangers)  # (11 %: some of their inliers are true)
    assert scorer.pairs_carried([view], pairs, inliers, doppelgangers) > few + 100
    assert scorer.pairs_carried([correct], pairs, inliers, set()) == 0.0
    off = ConflictScorer(transfer_error=None)
    assert off.pairs_carried([correct], pairs, inliers, true_pairs) == 0.0


def test_step_10_refuses_a_database_another_process_wrote_to_meanwhile(
    turntable, turntable_known, tmp_path
):
    """Each attempt maps a fresh copy of the user's database: when another process wrote to
    it since the scoring began, the scorer stops (exit 14) before mapping it."""
    from xdg_filter.errors import DatabaseChanged

    view, pairs, inliers, p, _, _ = _moved_stretch_state(turntable, turntable_known)
    database, stamp = _stamped_copy(turntable, tmp_path)
    _another_tool_writes(database)
    scorer = ConflictScorer(repair_breaks=True)
    details = {"breaks_left": scorer.breaks_left([view], pairs, inliers)}
    details.update(mapping_seconds=0.0, mappings=1)
    before = dict(p)
    with pytest.raises(DatabaseChanged, match="another process wrote to the database"):
        scorer.repaired(database, turntable.image_path, pairs, inliers, p, [view], stamp, details)
    assert p == before


def test_a_failed_mapping_of_a_private_copy_names_the_users_database(synthetic, tmp_path):
    """The rounds and step 10 map private copies through one helper: when the mapper cannot
    run (here its model folder cannot be made: a file is in the way) the error names the
    user's database and says nothing was edited (exit 12)."""
    from xdg_filter.errors import ExitCode, MappingError

    copy = tmp_path / "copy.db"
    shutil.copy(synthetic.database, copy)
    blocker = tmp_path / "a file"
    blocker.write_text("")
    message = "the conflict scorer's mapping of a private copy failed \\(nothing was edited\\)"
    with pytest.raises(MappingError, match=message) as caught:
        map_copy(synthetic.database, copy, None, blocker / "model", ConflictScorer(), 0)
    assert str(caught.value).startswith(str(synthetic.database))
    assert caught.value.code == ExitCode.MAPPING


def test_a_repair_setting_that_is_not_a_flag_is_refused():
    with pytest.raises(ValueError, match="repair_breaks must be True or False"):
        ConflictScorer(repair_breaks=1)


def test_break_settings_out_of_range_are_refused():
    with pytest.raises(ValueError, match="break_inliers must be >= 1"):
        ConflictScorer(break_inliers=0)
    with pytest.raises(ValueError, match="break_share must be in"):
        ConflictScorer(break_share=1.0)


def test_a_seam_share_ends_the_stretches_where_the_model_carries_less_of_a_pair(
    turntable, turntable_known
):
    """``seam_share``: a consecutive pair the model carries less of ends a stretch. The moved
    photos' stretch lies between two breaks, so it is found at any seam share; at 1.0 (every
    pair a seam: none is carried more than wholly) shorter stretches beside the breaks are
    candidates too. Out of range, it is refused."""
    view, pairs, inliers, p, _, moved = _moved_stretch_state(turntable, turntable_known)
    at = {
        share: ConflictScorer(repair_breaks=True, seam_share=share).repair_stretches(
            view, pairs, inliers, p
        )
        for share in (0.35, 0.7, 1.0)
    }
    for found in at.values():
        assert any(sorted(f.tolist()) == sorted(moved.tolist()) for f in found)
    assert [len(f) for f in at[0.35]] == [len(f) for f in at[0.7]] == [len(moved)]
    assert min(len(f) for f in at[1.0]) < len(moved) and len(at[1.0]) > len(at[0.7])
    for wrong in (0.0, 1.5):
        with pytest.raises(ValueError, match="seam_share must be in"):
            ConflictScorer(seam_share=wrong)


def test_only_the_end_pairs_that_are_breaks_stay_in_a_stretchs_attempt(turntable, turntable_known):
    """Step 10 keeps, of the consecutive pairs at a stretch's ends, only those the model carries
    under ``break_share`` of (the breaks, true by step 9); an end the model carries more of is
    cut with the stretch's other pairs to the rest. The moved stretch lies between two breaks:
    both stay. At seam share 1.0 the shorter stretches beside a break end at a pair the model
    carries: that end is cut, the break stays."""
    view, pairs, inliers, p, _, moved = _moved_stretch_state(turntable, turntable_known)
    breaks = {b["pair_id"] for b in ConflictScorer().breaks_left([view], pairs, inliers)}
    scorer = ConflictScorer(repair_breaks=True, seam_share=1.0)
    names, cut, ends = scorer.stretch_attempt(view, np.sort(moved), pairs, inliers)
    assert (names, cut, ends) == stretch_cut(view, np.sort(moved), pairs)
    assert ends == breaks and len(ends) == 2
    shorter = [f for f in scorer.repair_stretches(view, pairs, inliers, p) if len(f) < len(moved)]
    assert shorter
    for stretch in shorter:
        _, every_cut, every_end = stretch_cut(view, stretch, pairs)
        _, cut, ends = scorer.stretch_attempt(view, stretch, pairs, inliers)
        assert ends == every_end & breaks and len(ends) == 1  # the break beside it
        assert cut == every_cut | (every_end - breaks) and not cut & ends


def test_an_end_pair_the_model_cannot_judge_stays_in_a_stretchs_attempt(turntable, turntable_known):
    """An end pair of a stretch with too few inliers on the model's 3D points to tell what the
    model carries of it (step 8's NaN) stays, as every end pair did before session 27: here
    the seam end of a stretch beside a break, which is cut when its inliers can be judged."""
    view, pairs, inliers, p, _, moved = _moved_stretch_state(turntable, turntable_known)
    breaks = {b["pair_id"] for b in ConflictScorer().breaks_left([view], pairs, inliers)}
    scorer = ConflictScorer(repair_breaks=True, seam_share=1.0)
    stretch = next(
        f for f in scorer.repair_stretches(view, pairs, inliers, p) if len(f) < len(moved)
    )
    _, every_cut, every_end = stretch_cut(view, stretch, pairs)
    (seam_end,) = every_end - breaks
    assert seam_end in scorer.stretch_attempt(view, stretch, pairs, inliers)[1]  # judged: cut
    unjudged = inliers | {seam_end: inliers[seam_end][:0]}  # no inlier left to carry
    _, cut, ends = scorer.stretch_attempt(view, stretch, pairs, unjudged)
    assert ends == every_end and cut == every_cut


def test_the_consecutive_photos_carried_are_more_in_the_correct_model(turntable, turntable_known):
    """Step 10's measure: the inliers of consecutive photos' pairs that a model carries, summed
    over its candidate pairs of photos taken one after the other. The correct model carries
    what the model with a stretch moved to its twin's place leaves apart at the stretch's two
    breaks; the sum is each pair's inliers times its transferred share. Nothing without a
    transfer (``transfer_error=None``) or without names (no capture order)."""
    view, pairs, inliers, _, order, _ = _moved_stretch_state(turntable, turntable_known)
    correct = ModelView.from_reconstruction(turntable_known)
    scorer = ConflictScorer()
    moved, right = (scorer.consecutive_carried([v], pairs, inliers) for v in (view, correct))
    breaks = scorer.breaks_left([view], pairs, inliers)
    assert right - moved > 0.5 * sum(b["inliers"] for b in breaks) > 0
    position = {int(r): k for k, r in enumerate(order.tolist())}
    row = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    steps = [
        (pid, row[a], row[b])
        for pid, a, b in pairs
        if a in row and b in row and abs(position[row[a]] - position[row[b]]) == 1
    ]
    shares = transferred_shares(
        view, np.array([e[1:] for e in steps]), [inliers[e[0]] for e in steps]
    )
    counts = np.array([len(inliers[e[0]]) for e in steps])
    assert moved == pytest.approx(np.nansum(counts * shares))
    assert ConflictScorer(transfer_error=None).consecutive_carried([view], pairs, inliers) == 0
    view.names = None
    assert scorer.consecutive_carried([view], pairs, inliers) == 0


@pytest.mark.slow
def test_photos_named_in_no_order_of_capture_skip_the_capture_order_steps_and_stay_repaired(
    turntable, tmp_path
):
    """The turntable with its photos' names shuffled (session 29): before, step 9 read two
    random neighbours by name that the model puts apart -- a doppelganger pair -- as a break,
    and step 10 kept such pairs as a stretch's ends and folded the scene again (3 doppelganger
    pairs kept). Now the names are not trusted as an order of capture: steps 2, 4, 9 and 10
    are skipped -- the scores are exactly those with them off -- the summary says so, and the
    mapping without the removed pairs is correct."""
    from xdg_filter.demo.build import neutralise_pairs, run_mapping
    from xdg_filter.demo.fold import fold_report

    scene = load_example("evaluate_dev_scenes").shuffle_names(turntable, 1, tmp_path)
    inputs = _inputs(scene.database_path, scene.image_path)
    scorer = ConflictScorer()
    scores = scorer.score(inputs)
    details = scorer.details
    assert not details["capture_order"]["trusted"]
    assert details["breaks_left"] == [] and "break_repair" not in details
    assert not any(s["source"] != "camera graph" for r in details["rounds"] for s in r["splits"])
    assert "no order of capture" in details["looked_at"] and not scores.warnings
    assert scorer._in_order  # this run's: the next run judges its own names
    off = ConflictScorer(sequence_breaks=0, break_inliers=None).score(inputs)
    assert scores.p_match == off.p_match
    database = tmp_path / "judged.db"
    shutil.copy(scene.database_path, database)
    neutralise_pairs(database, [pid for pid, v in scores.p_match.items() if v < 0.8])
    report = fold_report(run_mapping(database, scene.image_path, tmp_path / "sparse"), scene)
    assert report.verdict == "correct"
