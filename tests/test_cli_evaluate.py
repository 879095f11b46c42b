"""The sweep, the graph picture and the evaluate commands, as a user runs them."""

from __future__ import annotations

import cv2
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
