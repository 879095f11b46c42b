"""Labelled pair lists (text, .npy), score TSVs, and matching labels to scores by name."""

import io
import os
import pickle

import numpy as np
import pytest

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.errors import ExitCode, XdgFilterError
from xdg_filter.evaluate import (
    EvaluationError,
    load_pair_list_npy,
    match_scores,
    read_labelled_pairs,
    read_scores_tsv,
    scores_by_name,
)

SCORE_HEADER = "image1\timage2\tp_match\tinliers\tpair_id\n"


def write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_text_pairs_skip_comments_and_blank_lines_and_keep_row_order(tmp_path):
    path = write(tmp_path / "pairs.txt", "# name name label\n\na.jpg b.jpg 1\n  c.jpg a.jpg 0 \n")
    pairs = read_labelled_pairs(path)
    assert [(p.name1, p.name2, p.label) for p in pairs] == [
        ("a.jpg", "b.jpg", 1),
        ("c.jpg", "a.jpg", 0),
    ]
    assert pairs[1].source == f"{path}:4"


def test_text_pairs_with_a_tab_allow_spaces_in_names(tmp_path):
    path = write(tmp_path / "pairs.txt", "my photo 1.jpg\tmy photo 2.jpg\t1\n")
    assert read_labelled_pairs(path)[0].name2 == "my photo 2.jpg"


def test_text_pairs_ignore_extra_columns(tmp_path):
    path = write(tmp_path / "pairs.txt", "a b 0 250\n")
    assert read_labelled_pairs(path)[0].label == 0


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("a.jpg b.jpg", "pairs.txt:2: expected 'image1 image2 label', got 2 field"),
        ("a.jpg b.jpg 2", "pairs.txt:2: label '2' is not 0"),
        ("a.jpg b.jpg yes", "pairs.txt:2: label 'yes' is not 0"),
        ("a.jpg a.jpg 1", "pairs.txt:2: a pair of an image with itself"),
    ],
)
def test_a_malformed_text_line_is_reported_with_its_line_number(tmp_path, line, message):
    path = write(tmp_path / "pairs.txt", f"x.jpg y.jpg 1\n{line}\n")
    with pytest.raises(EvaluationError, match=message):
        read_labelled_pairs(path)


def test_one_pair_with_two_labels_is_an_error_naming_both_lines(tmp_path):
    path = write(tmp_path / "pairs.txt", "a b 1\nc d 0\nb a 0\n")
    with pytest.raises(EvaluationError, match=r"pairs.txt:3: .* but .*pairs.txt:1 labels it 1"):
        read_labelled_pairs(path)


def test_an_empty_or_missing_pair_file_is_an_error(tmp_path):
    with pytest.raises(EvaluationError, match="holds no labelled pairs"):
        read_labelled_pairs(write(tmp_path / "pairs.txt", "# nothing\n\n"))
    with pytest.raises(EvaluationError, match="does not exist"):
        read_labelled_pairs(tmp_path / "missing.txt")


def test_an_xdg_string_pair_list_loads_without_pickle(tmp_path):
    # XDG's pairs_list.npy: rows [name1, name2, label, n_inliers, pair_id], all strings.
    rows = np.array([["a.jpg", "b.jpg", "1", "120", "7"], ["a.jpg", "c.jpg", "0", "40", "8"]])
    np.save(tmp_path / "pairs_list.npy", rows)
    pairs = read_labelled_pairs(tmp_path / "pairs_list.npy")
    assert [(p.name1, p.name2, p.label) for p in pairs] == [
        ("a.jpg", "b.jpg", 1),
        ("a.jpg", "c.jpg", 0),
    ]


def test_a_doppelgangers_object_pair_list_loads_through_the_restricted_unpickler(tmp_path):
    # Doppelgangers' test_pairs.npy: [img0, img1, label, num_matches] of mixed types.
    rows = np.array([["a.jpg", "b.jpg", 1, 120], ["c.jpg", "d.jpg", np.int64(0), 35]], dtype=object)
    np.save(tmp_path / "test_pairs.npy", rows, allow_pickle=True)
    pairs = read_labelled_pairs(tmp_path / "test_pairs.npy")
    assert [(p.name1, p.name2, p.label) for p in pairs] == [
        ("a.jpg", "b.jpg", 1),
        ("c.jpg", "d.jpg", 0),
    ]
    assert pairs[1].source.endswith("test_pairs.npy:row 1")


class _Payload:
    """Would create a folder when unpickled by an unrestricted loader."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def test_a_pickle_that_would_run_code_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    rows = np.array([["a.jpg", "b.jpg", 1, _Payload(str(marker))]], dtype=object)
    np.save(tmp_path / "evil.npy", rows, allow_pickle=True)
    with pytest.raises(EvaluationError, match="refused without running it"):
        load_pair_list_npy(tmp_path / "evil.npy")
    assert not marker.exists()
    # The payload is real: an unrestricted load would have run it.
    np.load(tmp_path / "evil.npy", allow_pickle=True)
    assert marker.exists()


def test_an_npy_that_is_not_a_table_of_three_columns_is_an_error(tmp_path):
    np.save(tmp_path / "two.npy", np.array([["a", "b"]]))
    with pytest.raises(EvaluationError, match=r"3\+ columns.*shape \(1, 2\)"):
        read_labelled_pairs(tmp_path / "two.npy")


def test_an_npy_object_array_with_a_non_scalar_cell_is_refused(tmp_path):
    rows = np.empty((1, 3), dtype=object)
    rows[0] = ["a", "b", [1]]
    with open(tmp_path / "nested.npy", "wb") as file:
        np.lib.format.write_array(file, rows, allow_pickle=True)
    with pytest.raises(EvaluationError, match="cells must be strings or numbers; found list"):
        load_pair_list_npy(tmp_path / "nested.npy")


def test_a_file_that_is_not_npy_is_an_error(tmp_path):
    with pytest.raises(EvaluationError, match="not a readable .npy"):
        load_pair_list_npy(write(tmp_path / "pairs.npy", "a b 1\n"))
    with open(tmp_path / "pickle.npy", "wb") as file:
        pickle.dump([1, 2], file)
    with pytest.raises(EvaluationError, match="not a readable .npy"):
        load_pair_list_npy(tmp_path / "pickle.npy")


def npy_bytes(save, rows):
    buffer = io.BytesIO()
    save(buffer, rows)
    return buffer.getvalue()


ROWS = np.array([["a.jpg", "b.jpg", "1"]])


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "No data left in file"),  # np.load: EOFError
        (npy_bytes(np.save, ROWS).replace(b"(1, 3)", b"(1, 3 "), "EOF in multi-line"),  # TokenError
        (npy_bytes(np.savez, ROWS)[:30], "File is not a zip file"),  # BadZipFile
        (npy_bytes(np.savez, ROWS), r"a .npz archive \(arrays: arr_0\), not a .npy array"),
    ],
    ids=["empty", "bad header", "truncated npz", "npz"],
)
def test_a_broken_npy_or_an_npz_named_npy_is_an_error(tmp_path, data, message):
    path = tmp_path / "pairs.npy"
    path.write_bytes(data)
    with pytest.raises(EvaluationError, match=message):
        load_pair_list_npy(path)


def test_scores_tsv_keys_pairs_by_unordered_names_and_ignores_extra_columns(tmp_path):
    path = write(tmp_path / "s.tsv", SCORE_HEADER + "b.jpg\ta.jpg\t0.25\t80\t3\n\n")
    assert read_scores_tsv(path) == {("a.jpg", "b.jpg"): 0.25}


def test_scores_tsv_columns_may_come_in_any_order(tmp_path):
    path = write(tmp_path / "s.tsv", "pair_id\tp_match\timage2\timage1\n3\t1\tb\ta\n")
    assert read_scores_tsv(path) == {("a", "b"): 1.0}


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("a\tb\t1.5\t1\t1\n", r"s.tsv:2: p_match 1.5 is outside \[0, 1\]"),
        ("a\tb\tnan\t1\t1\n", r"s.tsv:2: p_match nan is outside"),
        ("a\tb\n", "s.tsv:2: expected tab-separated image1, image2, p_match"),
        ("a\tb\t0.5\t1\t1\nb\ta\t0.7\t1\t1\n", "s.tsv:3: pair b a scored 0.7 here but 0.5 at"),
    ],
)
def test_a_malformed_score_line_is_reported_with_its_line_number(tmp_path, body, message):
    path = write(tmp_path / "s.tsv", SCORE_HEADER + body)
    with pytest.raises(XdgFilterError, match=message) as raised:
        read_scores_tsv(path)
    assert raised.value.code == ExitCode.SCORES


def test_a_pair_scored_twice_alike_in_either_order_is_one_score(tmp_path):
    path = write(tmp_path / "s.tsv", SCORE_HEADER + "a\tb\t0.5\t1\t1\nb\ta\t0.5\t1\t1\n")
    assert read_scores_tsv(path) == {("a", "b"): 0.5}


def test_a_score_file_without_scores_is_an_error(tmp_path):
    with pytest.raises(EvaluationError, match="holds no scores"):
        read_scores_tsv(write(tmp_path / "s.tsv", SCORE_HEADER))
    with pytest.raises(XdgFilterError, match="no such score file"):
        read_scores_tsv(tmp_path / "missing.tsv")


def test_labels_meet_their_scores_by_unordered_name_pair(tmp_path):
    pairs = read_labelled_pairs(write(tmp_path / "p.txt", "a b 1\nc a 0\n"))
    scores = {("a", "b"): 0.9, ("a", "c"): 0.2, ("b", "c"): 0.5}  # (b, c) has no label: ignored
    labels, p_match = match_scores(pairs, scores)
    assert labels.tolist() == [1, 0]
    assert p_match.tolist() == [0.9, 0.2]


def test_labels_without_scores_list_unknown_names_and_unscored_pairs(tmp_path):
    pairs = read_labelled_pairs(write(tmp_path / "p.txt", "a b 1\na z.jpg 0\nb c 0\n"))
    with pytest.raises(EvaluationError) as raised:
        match_scores(pairs, {("a", "b"): 0.9, ("a", "c"): 0.1})
    message = str(raised.value)
    assert "2 of 3 labelled pairs have no score" in message
    assert "1 image name(s) appear in no scored pair: z.jpg" in message
    assert "1 pair(s) of known images have no score: b c (" in message
    assert raised.value.code == ExitCode.SCORES


def test_scorer_output_by_pair_id_is_rekeyed_by_image_names():
    candidates = [
        CandidatePair(7, 1, 2, "b.jpg", "a.jpg", 100, 90, 2),
        CandidatePair(9, 1, 3, "b.jpg", "c.jpg", 100, 90, 2),
    ]
    assert scores_by_name(candidates, {7: 0.75}) == {("a.jpg", "b.jpg"): 0.75}
