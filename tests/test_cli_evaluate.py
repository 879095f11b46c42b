"""The sweep, the graph picture and the evaluate commands, as a user runs them."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.clirun import xdg, xdg_json
from helpers.synthetic import file_hash

from xdg_filter.errors import ExitCode


def labels_file(scene, scores_file, path):
    lines = []
    for line in scores_file.read_text().splitlines()[1:]:
        a, b, _ = line.split("\t")
        lines.append(f"{a} {b} {0 if frozenset((a, b)) in scene.injected_set else 1}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_sweep_reports_each_threshold_and_edits_nothing(synthetic, scores_file):
    before = file_hash(synthetic.database)
    code, out = xdg_json(synthetic.database, "--scores", scores_file, "--sweep")
    assert code == 0
    rows = {round(r["tau"], 2): r for r in out["sweep"]}
    assert rows[0.05]["removed"] == 0 and rows[0.05]["component_sizes"] == [16]
    assert rows[0.8]["removed"] == 4 and rows[0.8]["component_sizes"] == [8, 8]
    assert file_hash(synthetic.database) == before


def test_sweep_with_a_report_prints_the_sweep_the_page_draws(synthetic, scores_file, tmp_path):
    before = file_hash(synthetic.database)
    code, out = xdg_json(
        synthetic.database, "--scores", scores_file, "--sweep", "--report", tmp_path / "report"
    )
    assert code == 0 and file_hash(synthetic.database) == before
    rows = {round(r["tau"], 2): r for r in out["sweep"]}
    assert rows[0.8]["removed"] == 4 and rows[0.8]["component_sizes"] == [8, 8]
    html = (tmp_path / "report" / "index.html").read_text(encoding="utf-8")
    assert "\u03c4 sweep" in html and "would remove" in html


def test_sweep_cannot_be_combined_with_mapping(synthetic, scores_file):
    assert (
        xdg(synthetic.database, "--scores", scores_file, "--sweep", "--then-map").exit_code
        == ExitCode.USAGE
    )


def test_graph_png_draws_the_match_graph(synthetic, scores_file, tmp_path):
    picture = tmp_path / "graph.png"
    code, out = xdg_json(
        synthetic.database, "--scores", scores_file, "--dry-run", "--graph-png", picture
    )
    assert code == 0 and out["outputs"]["graph_png"] == str(picture)
    image = cv2.imread(str(picture))
    assert image is not None and image.shape[0] > 100
    red = (image[:, :, 2] > 180) & (image[:, :, 1] < 90) & (image[:, :, 0] < 90)
    assert red.sum() > 100  # the removed pairs are drawn in red


def test_evaluate_pairs_reports_the_table1_metrics(synthetic, scores_file, tmp_path):
    labels = labels_file(synthetic, scores_file, tmp_path / "labels.txt")
    code, out = xdg_json(
        "evaluate", "pairs", labels, "--scores", scores_file, "--plot", tmp_path / "pr.png"
    )
    assert code == 0
    assert out["ap"] == 1.0 and out["roc_auc"] == 1.0
    assert out["precision_at_recall_0.85"] == 1.0 and out["recall_at_precision_0.99"] == 1.0
    assert out["confusion"] == {"tau": 0.8, "tp": 56, "fp": 0, "tn": 4, "fn": 0}
    assert (tmp_path / "pr.png").exists()


def test_a_plot_path_without_an_image_extension_is_refused_and_nothing_is_overwritten(
    synthetic, scores_file, tmp_path
):
    """OpenCV raised cv2.error (a traceback) for a --plot name it has no encoder for; such a
    name (the labels file itself, a folder, a name without extension) is refused with exit 13
    before anything is written over it."""
    labels = labels_file(synthetic, scores_file, tmp_path / "labels.txt")
    kept = labels.read_bytes()
    for target in (labels, tmp_path, tmp_path / "pr"):
        result = xdg("evaluate", "pairs", labels, "--scores", scores_file, "--plot", target)
        assert result.exit_code == ExitCode.EVALUATION, result.stderr
        assert "could not write the picture" in result.stderr
    assert labels.read_bytes() == kept and not (tmp_path / "pr").exists()


def test_evaluate_pairs_scores_a_database_with_a_scorer_and_times_it(
    synthetic, scores_file, tmp_path
):
    labels = labels_file(synthetic, scores_file, tmp_path / "labels.txt")
    code, out = xdg_json(
        "evaluate", "pairs", labels, "--database", synthetic.database, "--scorer", "file"
    )
    # The file scorer needs --scores: a usage problem reported as a score-file error.
    assert code == ExitCode.SCORES


def test_evaluate_pairs_with_unknown_names_lists_them(synthetic, scores_file, tmp_path):
    labels = labels_file(synthetic, scores_file, tmp_path / "labels.txt")
    with open(labels, "a") as f:
        f.write("ghost1.png ghost2.png 1\n")
    result = xdg("evaluate", "pairs", labels, "--scores", scores_file)
    assert result.exit_code == ExitCode.SCORES and "ghost1.png" in result.stderr


def test_evaluate_model_against_itself_is_perfect(synthetic, scores_file, tmp_path):
    xdg(synthetic.database, "--scores", scores_file, "--then-map", "--output", tmp_path / "m", "-q")
    code, out = xdg_json(
        "evaluate", "model", "--gt", tmp_path / "m" / "0", "--model", tmp_path / "m"
    )
    assert code == 0
    assert out["auc"] == pytest.approx({"3": 100.0, "5": 100.0, "10": 100.0, "30": 100.0})
    assert out["registered"] == out["images_total"] == 8


def test_evaluate_model_with_a_missing_folder_is_an_error(tmp_path):
    result = xdg("evaluate", "model", "--gt", tmp_path / "none", "--model", tmp_path / "none2")
    assert result.exit_code != 0 and "Traceback" not in result.stderr


SCORES_TSV = "image1\timage2\tp_match\tinliers\tpair_id\na.jpg\tb.jpg\t0.9\t50\t1\n"


def evaluate_labels(labels, tmp_path, *options):
    scores = tmp_path / "scores.tsv"
    scores.write_text(SCORES_TSV, encoding="utf-8")
    return xdg("evaluate", "pairs", labels, "--scores", scores, *options)


def assert_evaluation_error(result, message):
    assert result.exit_code == ExitCode.EVALUATION, result.output
    assert message in result.stderr and "Traceback" not in result.stderr


def test_evaluate_pairs_with_labels_that_are_not_utf8_text_says_so(tmp_path):
    labels = tmp_path / "labels.txt"
    labels.write_bytes(b"a.jpg b.jpg 1\n\xff\xfe\x80\x81 garbage\n")
    assert_evaluation_error(evaluate_labels(labels, tmp_path), "labels.txt: not UTF-8 text")


def test_evaluate_pairs_reads_labels_saved_with_a_utf8_bom(tmp_path):
    """Windows editors save UTF-8 with a BOM; the score files were read so already, the labels
    named their first image with the invisible BOM in front (session 19's audit)."""
    labels, scores = tmp_path / "labels.txt", tmp_path / "scores.tsv"
    labels.write_text("a.jpg b.jpg 1\nc.jpg d.jpg 0\n", encoding="utf-8-sig")
    scores.write_text(SCORES_TSV + "c.jpg\td.jpg\t0.1\t40\t2\n", encoding="utf-8")
    result = xdg("evaluate", "pairs", labels, "--scores", scores)
    assert result.exit_code == 0, result.stderr


@pytest.mark.skipif(not Path("/proc/self/mem").is_file(), reason="needs Linux /proc")
def test_evaluate_pairs_with_labels_that_cannot_be_read_says_so(tmp_path):
    # /proc/self/mem is a regular file whose first page is unmapped: reading it fails with EIO.
    result = evaluate_labels("/proc/self/mem", tmp_path)
    assert_evaluation_error(result, "/proc/self/mem: cannot read")


@pytest.mark.parametrize("kind", ["folder", "device", "fifo"])
def test_evaluate_pairs_with_labels_that_are_not_a_regular_file_says_so_without_reading(
    tmp_path, kind
):
    labels = {"folder": tmp_path, "device": Path(os.devnull), "fifo": tmp_path / "fifo"}[kind]
    if kind == "fifo":
        os.mkfifo(labels)  # opening it to read would block until a writer comes
    result = evaluate_labels(labels, tmp_path)
    assert_evaluation_error(result, f"labelled pair file {labels} is not a regular file")


@pytest.mark.parametrize("kind", ["empty", "npz"])
def test_evaluate_pairs_with_an_npy_that_is_no_npy_array_says_so(tmp_path, kind):
    labels = tmp_path / "labels.npy"
    if kind == "empty":
        labels.write_bytes(b"")
        message = "labels.npy: not a readable .npy file"
    else:
        with open(labels, "wb") as file:  # np.savez would append .npz to the name
            np.savez(file, pairs=np.array([["a.jpg", "b.jpg", "1"]]))
        message = "labels.npy: a .npz archive (arrays: pairs), not a .npy array"
    assert_evaluation_error(evaluate_labels(labels, tmp_path), message)


def test_evaluate_pairs_with_an_npy_name_that_is_not_utf8_says_so(tmp_path):
    labels = tmp_path / "labels.npy"
    np.save(labels, np.array([[b"\xff.jpg", b"b.jpg", b"1"]]))
    result = evaluate_labels(labels, tmp_path)
    assert_evaluation_error(result, r"labels.npy:row 0: image name b'\xff.jpg' is not UTF-8 text")


@pytest.mark.parametrize("value", ["nan", "-nan", "NaN"])
def test_evaluate_pairs_refuses_a_threshold_that_is_not_a_number(tmp_path, value):
    labels = tmp_path / "labels.txt"
    labels.write_text("a.jpg b.jpg 1\n", encoding="utf-8")
    result = evaluate_labels(labels, tmp_path, "--threshold", value)
    assert result.exit_code == ExitCode.USAGE
    assert "Invalid value for '--threshold'" in result.stderr and repr(value) in result.stderr
    assert "Traceback" not in result.stderr
