"""The weight-free geometric scorer, on real COLMAP databases (pycolmap-built, no mocks)."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pytest

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.graph import node_labels
from xdg_filter.pipeline import FilterOptions, run
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.cues import consistent_inliers, diffuse, local_inliers
from xdg_filter.scorers.geometric import GeometricScorer, agreement_to_p
from xdg_filter.scorers.tracks import build_tracks, read_match_graph


def _inputs(database, keep=lambda c: True) -> ScoringInputs:
    with ColmapDatabase.open(database, writable=False) as db:
        candidates = [c for c in db.list_pairs(15).candidates if keep(c)]
        names = db.image_names()
    return ScoringInputs(candidates, database, None, names)


def _by_names(inputs: ScoringInputs, p_match: dict[int, float]) -> dict[frozenset, float]:
    return {frozenset((c.name1, c.name2)): p_match[c.pair_id] for c in inputs.candidates}


def test_injected_doppelganger_pairs_rank_below_every_true_pair(synthetic):
    inputs = _inputs(synthetic.database)
    scores = _by_names(inputs, GeometricScorer().score(inputs).p_match)
    injected = [p for pair, p in scores.items() if pair in synthetic.injected_set]
    true = [p for pair, p in scores.items() if pair not in synthetic.injected_set]
    assert len(injected) == 4
    assert max(injected) < min(true)


def test_default_threshold_removes_exactly_the_injected_pairs(synthetic):
    inputs = _inputs(synthetic.database)
    scores = _by_names(inputs, GeometricScorer().score(inputs).p_match)
    assert {pair for pair, p in scores.items() if p < 0.8} == synthetic.injected_set


def test_pipeline_with_the_geometric_scorer_splits_the_fold_into_two_models(synthetic, tmp_path):
    options = FilterOptions(
        database=synthetic.database, then_map=True, output=tmp_path / "sparse", num_threads=2
    )
    report = run(options, GeometricScorer())
    assert {frozenset((p.name1, p.name2)) for p in report.removed} == synthetic.injected_set
    assert sorted(m.registered for m in report.mapping.models) == [8, 8]


def test_same_input_gives_identical_scores_whatever_the_candidate_order(synthetic):
    inputs = _inputs(synthetic.database)
    first = GeometricScorer().score(inputs).p_match
    reordered = ScoringInputs(
        list(reversed(inputs.candidates)), inputs.database, None, inputs.image_names
    )
    second = GeometricScorer().score(reordered).p_match
    assert first == second


def test_scores_are_probabilities_for_every_candidate(synthetic):
    inputs = _inputs(synthetic.database)
    scores = GeometricScorer(use_unique_tracks=True).score(inputs).p_match
    assert set(scores) == {c.pair_id for c in inputs.candidates}
    assert all(0.0 <= p <= 1.0 for p in scores.values())


def test_empty_graph_gives_no_scores(synthetic):
    inputs = _inputs(synthetic.database, keep=lambda c: False)
    assert GeometricScorer().score(inputs).p_match == {}


def test_a_single_pair_has_no_evidence_against_it_and_is_kept(synthetic):
    inputs = _inputs(synthetic.database)
    single = ScoringInputs(inputs.candidates[:1], inputs.database, None, inputs.image_names)
    assert list(GeometricScorer().score(single).p_match.values()) == [1.0]


def test_a_chain_of_sequential_pairs_is_kept(synthetic):
    """No pair of a chain has a common neighbour, true or not: the cue must stay silent."""
    inputs = _inputs(synthetic.database)
    ids = {name: image_id for image_id, name in inputs.image_names.items()}
    names = synthetic.scene_a
    chain = {frozenset((ids[a], ids[b])) for a, b in zip(names[:-1], names[1:], strict=True)}
    chain_inputs = _inputs(
        synthetic.database, keep=lambda c: frozenset((c.image_id1, c.image_id2)) in chain
    )
    scores = GeometricScorer().score(chain_inputs).p_match
    assert len(scores) == len(synthetic.scene_a) - 1
    assert min(scores.values()) >= 0.8


def test_disconnected_graphs_are_scored_as_if_alone(synthetic):
    """Without the injected pairs the two scenes are disconnected; each keeps every pair."""
    both = _inputs(synthetic.database, keep=lambda c: not _is_injected(synthetic, c))
    scene_a = _inputs(
        synthetic.database, keep=lambda c: c.name1.startswith("A_") and c.name2.startswith("A_")
    )
    together = GeometricScorer().score(both).p_match
    alone = GeometricScorer().score(scene_a).p_match
    assert min(together.values()) >= 0.8
    assert {k: together[k] for k in alone} == pytest.approx(alone, abs=1e-12)


def _is_injected(synthetic, candidate) -> bool:
    return frozenset((candidate.name1, candidate.name2)) in synthetic.injected_set


def test_images_without_keypoints_change_nothing(synthetic, tmp_path):
    before = GeometricScorer().score(_inputs(synthetic.database)).p_match
    database = tmp_path / "with_empty_images.db"
    shutil.copy(synthetic.database, database)
    conn = sqlite3.connect(database)
    (camera_id,) = conn.execute("SELECT min(camera_id) FROM cameras").fetchone()
    conn.execute(
        "INSERT INTO images (image_id, name, camera_id) VALUES (900, 'empty.png', ?)", (camera_id,)
    )
    conn.execute("INSERT INTO keypoints VALUES (900, 0, 6, NULL)")
    conn.commit()
    conn.close()
    assert GeometricScorer().score(_inputs(database)).p_match == before


def test_a_pair_whose_inliers_are_missing_is_still_scored(synthetic, tmp_path):
    """A candidate listed with inliers whose blob is gone (a damaged row) gets a score."""
    inputs = _inputs(synthetic.database)
    database = tmp_path / "damaged.db"
    shutil.copy(synthetic.database, database)
    victim = inputs.candidates[0].pair_id
    conn = sqlite3.connect(database)
    conn.execute("UPDATE two_view_geometries SET data = NULL WHERE pair_id = ?", (victim,))
    conn.commit()
    conn.close()
    damaged = ScoringInputs(inputs.candidates, database, None, inputs.image_names)
    scores = GeometricScorer().score(damaged).p_match
    assert set(scores) == {c.pair_id for c in inputs.candidates}


def test_union_find_labels_every_component_by_its_smallest_node():
    u = np.array([5, 3, 9, 1, 7], dtype=np.int64)
    v = np.array([3, 1, 8, 0, 7], dtype=np.int64)
    labels = node_labels(10, u, v)
    assert labels.tolist() == [0, 0, 2, 0, 4, 0, 6, 7, 8, 8]


def test_tracks_of_the_synthetic_scene_follow_its_points(synthetic):
    inputs = _inputs(synthetic.database, keep=lambda c: not _is_injected(synthetic, c))
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        graph = read_match_graph(db, inputs.candidates)
    tracks = build_tracks(graph)
    # Two copies of 200 points, every point seen by most of the 8 images of its copy.
    assert 300 <= tracks.length.size <= 400
    assert not tracks.conflicting.any()


def test_agreement_map_puts_the_threshold_at_the_chosen_cosine():
    p = agreement_to_p(np.array([0.0, 0.25, 0.5, 0.75, 1.0]), 0.5)
    assert p.tolist() == pytest.approx([0.0, 0.4, 0.8, 0.9, 1.0])


# The demo scene is the hard case: almost every photo of copy A matches almost every photo of
# copy B (101 of 240 pairs are doppelgangers, as strong and as track-consistent as the true
# pairs), and the true pairs inside a copy's block of facade views have 0-1 % context inliers.
# Cues measured on it that did NOT separate its doppelganger pairs, so nobody re-tries them
# blind: a per-pair Cui & Tan missing-correspondence cue (AUC 0.62); rotation and
# translation-direction closure of triangles (the fold is a rigid shift, a consistent world);
# the footprint overlap of a pair's matches in a third image (AUC 0.54); the neighbourhood
# cosine over all inliers and direct neighbours (the first version of this scorer: 18 of 101
# removed, still folded); a soft IDF weight per track (log N / length) instead of the hard
# length quantile (0-19 of 101 removed). What works is the cosine over local support, three hops
# deep (cues.local_inliers, cues.diffuse).
@pytest.mark.slow
def test_the_demo_scene_is_repaired(demo_scene, tmp_path):
    from xdg_filter.demo.build import neutralise_pairs, run_mapping
    from xdg_filter.demo.fold import fold_report

    inputs = _inputs(demo_scene.database_path)
    scores = GeometricScorer().score(inputs).p_match
    removed = [pair_id for pair_id, p in scores.items() if p < 0.8]
    doppelgangers = set(demo_scene.doppelganger_pair_ids)
    assert len(doppelgangers & set(removed)) >= 0.8 * len(doppelgangers)  # measured 92 of 101
    assert len(set(removed) - doppelgangers) <= 5  # measured 0 of 139 true pairs
    database = tmp_path / "database.db"
    shutil.copy(demo_scene.database_path, database)
    neutralise_pairs(database, removed)
    report = fold_report(
        run_mapping(database, demo_scene.image_path, tmp_path / "sparse"), demo_scene
    )
    assert not report.folded, report.summary()
    assert report.one_model, report.summary()


@pytest.mark.slow
def test_doppelganger_pairs_of_the_demo_have_almost_no_local_support(demo_scene):
    """Their inliers lie on the long tracks that join the two copies' facades."""
    inputs = _inputs(demo_scene.database_path)
    with ColmapDatabase.open(demo_scene.database_path, writable=False) as db:
        graph = read_match_graph(db, inputs.candidates)
    tracks = build_tracks(graph)
    fraction = local_inliers(graph, tracks, 0.75, clean=True) / graph.num_inliers
    doppelganger = np.isin(graph.pair_ids, list(demo_scene.doppelganger_pair_ids))
    assert np.median(fraction[doppelganger]) < 0.05  # measured 0.006
    assert np.median(fraction[~doppelganger]) > 0.2  # measured 0.28


def test_local_inliers_at_the_full_quantile_are_the_consistent_inliers(synthetic):
    inputs = _inputs(synthetic.database)
    with ColmapDatabase.open(synthetic.database, writable=False) as db:
        graph = read_match_graph(db, inputs.candidates)
    tracks = build_tracks(graph)
    assert (
        local_inliers(graph, tracks, 1.0, clean=True) == consistent_inliers(graph, tracks)
    ).all()


def test_diffusion_reaches_exactly_as_many_hops_as_asked():
    chain = np.zeros((4, 4), dtype=np.float32)
    for i in range(3):
        chain[i, i + 1] = chain[i + 1, i] = 2.0
    one, two, three = (diffuse(chain, hops) for hops in (1, 2, 3))
    for reach in (one, two, three):
        assert np.allclose(reach, reach.T) and (np.diag(reach) == 0).all()
    assert one[0, 1] == pytest.approx(2.0 / np.sqrt(2.0 * 4.0)) and one[0, 2] == 0.0
    assert two[0, 2] > 0.0 and two[0, 3] == 0.0
    assert three[0, 3] > 0.0
    # An isolated image reaches nobody, and nobody reaches it.
    isolated = np.zeros((5, 5), dtype=np.float32)
    isolated[:4, :4] = chain
    assert not diffuse(isolated, 3)[4].any() and not diffuse(isolated, 3)[:, 4].any()


@pytest.mark.parametrize(
    "kwargs", [{"hops": 0}, {"local_quantile": 0.0}, {"local_quantile": 1.5}, {"rounds": 0}]
)
def test_settings_out_of_range_are_refused(kwargs):
    with pytest.raises(ValueError):
        GeometricScorer(**kwargs)
