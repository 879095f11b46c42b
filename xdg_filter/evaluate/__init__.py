"""The paper's measuring instruments: pairwise metrics, pose AUC, the tau sweep, pictures."""

from xdg_filter.evaluate.errors import EvaluationError
from xdg_filter.evaluate.pair_files import (
    LabelledPair,
    load_pair_list_npy,
    match_scores,
    pair_key,
    read_labelled_pairs,
    read_scores_tsv,
    scores_by_name,
)
from xdg_filter.evaluate.pairs import (
    Confusion,
    PairEvaluation,
    average_precision,
    confusion_at,
    evaluate_pairs,
    precision_at_recall,
    precision_recall_curve,
    recall_at_precision,
    roc_auc,
)
from xdg_filter.evaluate.plots import draw_match_graph, draw_pair_evaluation
from xdg_filter.evaluate.poses import (
    AUC_THRESHOLDS_DEG,
    ModelEvaluation,
    ModelSummary,
    evaluate_model,
    evaluate_reconstructions,
    pair_errors,
    pose_auc,
    read_models,
)
from xdg_filter.evaluate.sweep import DEFAULT_TAUS, SweepRow, format_sweep_table, sweep_thresholds

__all__ = [
    "AUC_THRESHOLDS_DEG",
    "DEFAULT_TAUS",
    "Confusion",
    "EvaluationError",
    "LabelledPair",
    "ModelEvaluation",
    "ModelSummary",
    "PairEvaluation",
    "SweepRow",
    "average_precision",
    "confusion_at",
    "draw_match_graph",
    "draw_pair_evaluation",
    "evaluate_model",
    "evaluate_pairs",
    "evaluate_reconstructions",
    "format_sweep_table",
    "load_pair_list_npy",
    "match_scores",
    "pair_errors",
    "pair_key",
    "pose_auc",
    "precision_at_recall",
    "precision_recall_curve",
    "read_labelled_pairs",
    "read_models",
    "read_scores_tsv",
    "recall_at_precision",
    "roc_auc",
    "scores_by_name",
    "sweep_thresholds",
]
