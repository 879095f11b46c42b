"""``xdg-filter evaluate pairs|model``: the paper's measuring instruments on the command line."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from xdg_filter.cli_common import fail
from xdg_filter.cli_options import (
    images_option,
    json_option,
    min_inliers_option,
    scorer_option,
    threshold_option,
    xdg_model_options,
)
from xdg_filter.errors import XdgFilterError
from xdg_filter.evaluate import (
    draw_pair_evaluation,
    evaluate_model,
    evaluate_pairs,
    match_scores,
    pair_key,
    read_labelled_pairs,
    read_scores_tsv,
    scores_by_name,
)
from xdg_filter.scorers import ScorerOptions, ScoringInputs, make_scorer
from xdg_filter.steps import check_image_folder


@click.group("evaluate")
def evaluate() -> None:
    """Measure a scorer on labelled pairs, or a reconstruction against ground truth."""


@evaluate.command("pairs")
@click.argument("labels", type=click.Path(path_type=Path))
@click.option(
    "--scores",
    "scores_path",
    type=click.Path(path_type=Path),
    help="Scores TSV (image1 image2 p_match ...), e.g. from --scores-out.",
)
@click.option(
    "--database",
    type=click.Path(path_type=Path),
    help="Score the labelled pairs that are candidates of this COLMAP database with --scorer instead of reading --scores.",
)
@images_option(help="Image folder of --database.")
@scorer_option()
@xdg_model_options
@min_inliers_option()
@threshold_option(help="tau for the confusion counts (removed iff p < tau).")
@click.option(
    "--plot",
    type=click.Path(path_type=Path),
    help="Draw the precision-recall curve and the score histogram by label (PNG).",
)
@json_option()
def evaluate_pairs_command(
    labels,
    scores_path,
    database,
    images,
    scorer,
    weights,
    device,
    batch_size,
    resolution,
    dtype,
    min_inliers,
    threshold,
    plot,
    as_json,
):
    """AP, ROC AUC, P@R=0.85, R@P=0.99 and the confusion at tau for labelled pairs.

    LABELS: lines 'image1 image2 label' (label 1 = same surface, 0 = doppelganger), or a
    Doppelgangers / XDG .npy pair list with rows [img0, img1, label, ...].
    """
    try:
        labelled = read_labelled_pairs(labels)
        seconds = timed = None
        if scores_path is not None and database is None:
            scores = read_scores_tsv(scores_path)
        elif database is not None and scores_path is None:
            options = ScorerOptions(
                weights=weights,
                device=device,
                resolution=resolution,
                batch_size=batch_size,
                dtype=dtype,
                no_score_cache=True,  # ms_per_pair must time the model, not the store
            )
            scores, seconds, timed = score_labelled_pairs(
                labelled, database, images, scorer, options, min_inliers
            )
        else:
            raise click.UsageError("give exactly one of --scores FILE or --database DB")
        label_array, p_match = match_scores(labelled, scores)
        result = evaluate_pairs(label_array, p_match, threshold, seconds, timed)
        if plot is not None:
            draw_pair_evaluation(label_array, p_match, plot, tau=threshold)
    except XdgFilterError as err:
        fail(err)
    c = result.confusion
    click.echo(
        f"xdg-filter: {result.num_pairs} labelled pairs ({result.num_positive} same surface, "
        f"{result.num_negative} doppelganger)\n"
        f"  AP {result.ap:.4f}   ROC AUC {result.roc_auc:.4f}   "
        f"P@R=0.85 {result.precision_at_recall_085:.4f}   "
        f"R@P=0.99 {result.recall_at_precision_099:.4f}"
        + (f"   {result.ms_per_pair:.2f} ms/pair" if result.ms_per_pair is not None else "")
        + f"\n  at tau={threshold:g}: kept {c.true_positive} true + {c.false_positive} "
        f"doppelganger, removed {c.true_negative} doppelganger + {c.false_negative} true"
        + (f"\n  plot: {plot}" if plot is not None else ""),
        err=True,
    )
    if as_json:
        click.echo(json.dumps({"labels": str(labels), **result.to_json()}, indent=2))


def score_labelled_pairs(labelled, database, images, scorer_name, options, min_inliers):
    """Run a scorer on the database's candidates that carry a label; returns scores and time."""
    from xdg_filter.colmap.database import ColmapDatabase

    check_image_folder(images)
    with ColmapDatabase.open(database, writable=False) as db:
        candidates = db.list_pairs(min_inliers).candidates
        image_names = db.image_names()
    wanted = {p.key for p in labelled}
    chosen = [c for c in candidates if pair_key(c.name1, c.name2) in wanted]
    scorer = make_scorer(scorer_name, options)
    clock = time.perf_counter()
    result = scorer.score(ScoringInputs(chosen, Path(database), images, image_names))
    return scores_by_name(chosen, result.p_match), time.perf_counter() - clock, len(chosen)


@evaluate.command("model")
@click.option(
    "--gt",
    "gt",
    required=True,
    type=click.Path(path_type=Path),
    help="Ground-truth COLMAP model folder (text or binary).",
)
@click.option(
    "--model",
    "model",
    required=True,
    type=click.Path(path_type=Path),
    help="A model folder, or a folder of numbered models (sparse/0, sparse/1, ...).",
)
@json_option()
def evaluate_model_command(gt, model, as_json):
    """Pose AUC@3/5/10/30 over all ground-truth image pairs, and registered images per model.

    A pair's error is max(relative rotation error, relative translation direction error); a
    pair with an unregistered image, or with its two images in different models, is a failure.
    """
    try:
        result = evaluate_model(gt, model)
    except XdgFilterError as err:
        fail(err)
    out = result.to_json()
    auc = out["auc"]
    click.echo(
        f"xdg-filter: {model} against {gt}\n"
        f"  registered {out['registered']}/{out['images_total']} "
        f"({' + '.join(str(m['registered_in_gt']) for m in out['models']) or '0'} per model)\n"
        f"  pose AUC@3/5/10/30: {auc['3']:.1f} / {auc['5']:.1f} / {auc['10']:.1f} / "
        f"{auc['30']:.1f}",
        err=True,
    )
    if as_json:
        click.echo(json.dumps(out, indent=2))
