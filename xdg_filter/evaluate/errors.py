"""The errors the evaluation instruments raise."""

from __future__ import annotations

from xdg_filter.errors import ExitCode, XdgFilterError


class EvaluationError(XdgFilterError, ValueError):
    """Input an evaluation cannot use: a malformed pair list, one class only, no pairs.

    Also a ``ValueError``, so notebook code can catch it without knowing our error tree.
    """

    code = ExitCode.EVALUATION


class ScoresMismatch(EvaluationError):
    """Labels and scores that do not fit together (a labelled pair without a score, ...)."""

    code = ExitCode.SCORES
