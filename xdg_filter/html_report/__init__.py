"""The HTML report: every decision of a run, with its pairs drawn, readable offline.

``write_report(report, images, out_dir)`` writes it from a finished run's
:class:`~xdg_filter.report.Report`; ``rebuild_report(database, ...)`` recovers that report from
the database, its undo log and the score store without scoring again (``xdg-filter report``).
``report_dir_problem`` is the output-path check to run before any work.
"""

from xdg_filter.html_report.rebuild import Rebuilt, rebuild_report
from xdg_filter.html_report.write import (
    Written,
    report_dir_problem,
    sweep_of_report,
    write_report,
)

__all__ = [
    "Rebuilt",
    "Written",
    "rebuild_report",
    "report_dir_problem",
    "sweep_of_report",
    "write_report",
]
