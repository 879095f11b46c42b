"""Pairwise metrics: the paper's Table 1 protocol on labels and p(match) scores.

Conventions, used by every function here:

- the positive class is label 1 (same surface, the pair to *keep*); the score is p(match);
- at a threshold t a pair is predicted positive (kept) iff ``p_match >= t``, so a decision at
  tau removes a pair iff ``p_match < tau``;
- the thresholds of a curve are the distinct scores, so tied scores enter together, as one
  step: no tie is ever broken by row order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from xdg_filter.evaluate.errors import EvaluationError

RECALL_FOR_PRECISION = 0.85  # Table 1: precision at recall 0.85
PRECISION_FOR_RECALL = 0.99  # Table 1: recall at precision 0.99


def _validated(labels: ArrayLike, p_match: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    labels = np.asarray(labels)
    p_match = np.asarray(p_match, dtype=np.float64)
    if labels.ndim != 1 or p_match.shape != labels.shape:
        raise EvaluationError(
            f"labels and scores must be two 1-D arrays of one length; got shapes "
            f"{labels.shape} and {p_match.shape}"
        )
    if labels.size == 0:
        raise EvaluationError("no labelled pairs to evaluate")
    if not np.isin(labels, (0, 1)).all():
        raise EvaluationError("labels must be 0 (doppelganger) or 1 (same surface)")
    if not np.isfinite(p_match).all():
        raise EvaluationError("scores must be finite numbers")
    labels = labels.astype(np.int64)
    positives = int(labels.sum())
    if positives in (0, labels.size):
        which = "1 (same surface)" if positives else "0 (doppelganger)"
        raise EvaluationError(
            f"all {labels.size} labelled pairs are labelled {which}: AP, ROC AUC and the "
            "precision/recall operating points need pairs of both labels"
        )
    return labels, p_match


def precision_recall_curve(
    labels: ArrayLike, p_match: ArrayLike
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(precision, recall, thresholds)`` at each distinct score, highest threshold first.

    At threshold ``thresholds[k]`` the pairs with ``p_match >= thresholds[k]`` are kept;
    ``precision = TP / (TP + FP)`` and ``recall = TP / P`` over the kept pairs. The last point
    keeps every pair (recall 1).
    """
    labels, p_match = _validated(labels, p_match)
    order = np.argsort(-p_match, kind="stable")
    sorted_scores = p_match[order]
    true_kept = np.cumsum(labels[order])
    false_kept = np.cumsum(1 - labels[order])
    # The last index of each run of tied scores: a threshold admits all tied pairs at once.
    run_end = np.r_[sorted_scores[1:] != sorted_scores[:-1], True]
    true_kept, false_kept = true_kept[run_end], false_kept[run_end]
    precision = true_kept / (true_kept + false_kept)
    recall = true_kept / true_kept[-1]
    return precision, recall, sorted_scores[run_end]


def average_precision(labels: ArrayLike, p_match: ArrayLike) -> float:
    """AP = sum_k (R_k - R_{k-1}) * P_k over the distinct thresholds, R_0 = 0.

    Precision is taken at each step as is, not interpolated: sklearn's
    ``average_precision_score``.
    """
    precision, recall, _ = precision_recall_curve(labels, p_match)
    return float(np.sum(np.diff(recall, prepend=0.0) * precision))


def roc_auc(labels: ArrayLike, p_match: ArrayLike) -> float:
    """ROC AUC = P(score of a random label-1 pair > score of a random label-0 pair).

    A tie counts 1/2: the Mann-Whitney U statistic over average ranks, equal to the trapezoid
    area under the ROC curve through the distinct thresholds (sklearn's ``roc_auc_score``).
    """
    labels, p_match = _validated(labels, p_match)
    _, group, counts = np.unique(p_match, return_inverse=True, return_counts=True)
    # 1-based average rank of each tie group: tied scores share the mean of their ranks.
    average_rank = np.cumsum(counts) - (counts - 1) / 2.0
    ranks = average_rank[group]
    positives = int(labels.sum())
    negatives = labels.size - positives
    u = ranks[labels == 1].sum() - positives * (positives + 1) / 2.0
    return float(u / (positives * negatives))


def precision_at_recall(
    labels: ArrayLike, p_match: ArrayLike, recall: float = RECALL_FOR_PRECISION
) -> float:
    """The highest precision among the thresholds whose recall is >= ``recall``."""
    precisions, recalls, _ = precision_recall_curve(labels, p_match)
    return float(precisions[recalls >= recall].max())  # never empty: the last recall is 1


def recall_at_precision(
    labels: ArrayLike, p_match: ArrayLike, precision: float = PRECISION_FOR_RECALL
) -> float:
    """The highest recall among the thresholds whose precision is >= ``precision``; else 0."""
    precisions, recalls, _ = precision_recall_curve(labels, p_match)
    reaching = recalls[precisions >= precision]
    return float(reaching.max()) if reaching.size else 0.0


@dataclass(frozen=True)
class Confusion:
    """Decisions at tau against the labels; positive = label 1 = keep, removed iff p < tau.

    ``true_positive``: same-surface pairs kept; ``false_negative``: same-surface pairs removed
    (a loss to the reconstruction); ``true_negative``: doppelgangers removed;
    ``false_positive``: doppelgangers kept (what can still fold the model).
    """

    tau: float
    true_positive: int
    false_positive: int
    true_negative: int
    false_negative: int

    def to_json(self) -> dict[str, float | int]:
        return {
            "tau": self.tau,
            "tp": self.true_positive,
            "fp": self.false_positive,
            "tn": self.true_negative,
            "fn": self.false_negative,
        }


def confusion_at(labels: ArrayLike, p_match: ArrayLike, tau: float) -> Confusion:
    """Confusion counts of the decision "remove iff p_match < tau"."""
    labels = np.asarray(labels).astype(bool)
    kept = np.asarray(p_match, dtype=np.float64) >= tau
    return Confusion(
        tau=float(tau),
        true_positive=int(np.sum(kept & labels)),
        false_positive=int(np.sum(kept & ~labels)),
        true_negative=int(np.sum(~kept & ~labels)),
        false_negative=int(np.sum(~kept & labels)),
    )


@dataclass(frozen=True)
class PairEvaluation:
    """Every pairwise number of one evaluation; ``to_json`` is the ``--json`` object."""

    num_pairs: int
    num_positive: int
    num_negative: int
    ap: float
    roc_auc: float
    precision_at_recall_085: float
    recall_at_precision_099: float
    confusion: Confusion
    ms_per_pair: float | None

    def to_json(self) -> dict[str, object]:
        return {
            "num_pairs": self.num_pairs,
            "num_positive": self.num_positive,
            "num_negative": self.num_negative,
            "ap": self.ap,
            "roc_auc": self.roc_auc,
            "precision_at_recall_0.85": self.precision_at_recall_085,
            "recall_at_precision_0.99": self.recall_at_precision_099,
            "ms_per_pair": self.ms_per_pair,
            "confusion": self.confusion.to_json(),
        }


def evaluate_pairs(
    labels: ArrayLike,
    p_match: ArrayLike,
    tau: float,
    scoring_seconds: float | None = None,
    num_timed_pairs: int | None = None,
) -> PairEvaluation:
    """All pairwise metrics of ``p_match`` against ``labels`` (aligned arrays, shape (N,)).

    ``scoring_seconds``: wall time the scorer took for ``num_timed_pairs`` pairs (default N);
    ``ms_per_pair`` is then ``1000 * scoring_seconds / num_timed_pairs``, else None.
    Raises ``EvaluationError`` on empty input or when only one label occurs.
    """
    labels, p_match = _validated(labels, p_match)
    ms_per_pair = None
    if scoring_seconds is not None:
        timed = labels.size if num_timed_pairs is None else num_timed_pairs
        if timed <= 0:
            raise EvaluationError("the number of timed pairs must be positive")
        ms_per_pair = 1000.0 * scoring_seconds / timed
    positives = int(labels.sum())
    return PairEvaluation(
        num_pairs=int(labels.size),
        num_positive=positives,
        num_negative=int(labels.size) - positives,
        ap=average_precision(labels, p_match),
        roc_auc=roc_auc(labels, p_match),
        precision_at_recall_085=precision_at_recall(labels, p_match),
        recall_at_precision_099=recall_at_precision(labels, p_match),
        confusion=confusion_at(labels, p_match, tau),
        ms_per_pair=ms_per_pair,
    )
