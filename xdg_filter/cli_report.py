"""``xdg-filter report``: the HTML report of the latest run, rebuilt without scoring."""

from __future__ import annotations

from pathlib import Path

import click

from xdg_filter.cli_common import fail
from xdg_filter.cli_options import DatabasePath
from xdg_filter.errors import OutputError, XdgFilterError

REPORT_HELP = """Rebuild the HTML report of the latest filter run on DATABASE, without scoring.

\b
  xdg-filter report database.db --images images/ --out report/
  then open report/index.html (from a file:// URL, offline)

It reads the database (read-only), its undo log (DATABASE.xdg-undo.sqlite: the removed pairs,
their scores and inliers) and, when there is one, the XDG score store
(DATABASE.xdg-scores.sqlite: the kept pairs' scores), and the models that --then-map wrote
(sparse-xdg/ beside the database). The page says what it could not recover. OUT must be a new
or empty folder, or an earlier report.
"""


@click.command("report", help=REPORT_HELP, context_settings={"max_content_width": 100})
@click.argument("database", type=DatabasePath())
@click.option(
    "--images",
    type=click.Path(path_type=Path),
    help="The image folder (COLMAP's --image_path); without it pairs are drawn on grey.",
)
@click.option(
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="The report folder: OUT/index.html and its pictures.",
)
@click.option(
    "--score-cache",
    type=click.Path(path_type=Path),
    help="The XDG score store, if not beside the database.",
)
@click.option(
    "--model",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="The filtered models (a folder of 0/, 1/, ...). Default: sparse-xdg/ beside the database.",
)
@click.option(
    "--model-unfiltered",
    type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="The unfiltered models of --compare. Default: sparse-xdg-unfiltered/ beside the database.",
)
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def report_command(database, images, out, score_cache, model, model_unfiltered, quiet) -> None:
    from xdg_filter.html_report import rebuild_report, report_dir_problem, write_report
    from xdg_filter.steps import check_image_folder

    protected = [score_cache] if score_cache is not None else []
    problem = report_dir_problem(out, database, images, protected, option="--out")
    if problem:
        raise click.UsageError(problem)
    try:
        check_image_folder(images)
        rebuilt = rebuild_report(
            database,
            images=images,
            score_store=score_cache,
            models=model,
            models_unfiltered=model_unfiltered,
        )
        written = write_report(rebuilt.report, images, out, notes=rebuilt.notes)
    except XdgFilterError as err:
        fail(err)
    except OSError as err:  # --out under /proc, below a file, on a full disk
        fail(OutputError(f"{out}: cannot write the report ({err.strerror or err})"))
    if not quiet:
        report = rebuilt.report
        run = f"run {report.edit.run_id}" if report.edit is not None else "no applied run"
        click.echo(
            f"xdg-filter: report of {database} ({run}: {len(report.removed)} removed pairs, "
            f"{written.pictured} pairs drawn) in {written.index}",
            err=True,
        )
        for line in rebuilt.notes:
            click.echo(f"  note: {line}", err=True)
