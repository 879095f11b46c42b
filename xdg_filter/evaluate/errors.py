"""The one error the evaluation instruments raise."""

from __future__ import annotations

from xdg_filter.errors import ExitCode, XdgFilterError


class EvaluationError(XdgFilterError, ValueError):
    """Input an evaluation cannot use: a malformed pair list, labels without scores, one class only.

    Also a ``ValueError``, so notebook code can catch it without knowing our error tree. A
    label/score mismatch is raised with ``ExitCode.SCORES``.
    """

    code = ExitCode.EVALUATION
