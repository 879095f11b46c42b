"""``xdg-filter demo`` and ``xdg-filter weights``: parsing and printing only."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from xdg_filter.cli_common import fail
from xdg_filter.errors import Interrupted, XdgFilterError


@click.command("demo")
@click.option(
    "--folder",
    type=click.Path(path_type=Path),
    help="Build the scene here and keep it: a new or empty folder (default: a temporary folder, "
    "removed afterwards).",
)
@click.option(
    "--seed",
    type=click.IntRange(0, 2**32 - 1),
    default=0,
    show_default=True,
    help="Scene seed (textures, camera jitter).",
)
@click.option(
    "--scene",
    "scene_name",
    type=click.Choice(("street", "turntable", "duplicates", "symmetric")),
    default="street",
    show_default=True,
    help="street: two identical buildings; turntable, duplicates, symmetric: tabletop objects "
    "(a box with two identical sides, two identical boxes, a near-symmetric box on a plain table).",
)
@click.option(
    "--known-answer",
    is_flag=True,
    help="Filter with the renderer's ground truth instead of the weight-free scorer.",
)
@click.option(
    "--report",
    "report_dir",
    type=click.Path(path_type=Path),
    help="Write the HTML report of the filter run here (default with --folder: FOLDER/report).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the filter report as JSON on stdout.")
@click.option("--quiet", "-q", is_flag=True, help="Only the verdict.")
def demo_command(folder, seed, scene_name, known_answer, report_dir, as_json, quiet) -> None:
    """Render a scene with two identical buildings, match it, filter it, map before and after.

    Plain mapping folds the scene (images of one building registered at the other's place);
    the weight-free default of --scorer auto (the conflict scorer: no weights, no GPU; it maps
    a private copy to judge) removes the doppelganger pairs and the filtered database maps
    correctly. --scene turntable, duplicates or symmetric renders a tabletop object instead
    (the duplicates stay folded on about one seed in three, the near-symmetric box on its
    plain table on two seeds of the 23 tried). Exits 1 if the filter did not repair the fold.
    About a minute on 2 CPU cores (the tabletop scenes: two to three).
    """
    import tempfile

    from xdg_filter.demo.build import folder_problem
    from xdg_filter.demo.run import run_demo

    say = (lambda m: None) if quiet else (lambda m: click.echo(f"xdg-filter: {m}", err=True))
    if folder is not None and (problem := folder_problem(folder)):
        raise click.UsageError(problem)
    if report_dir is None and folder is not None:
        report_dir = folder / "report"
    with tempfile.TemporaryDirectory(prefix="xdg-filter-demo-") as scratch:
        where = folder or Path(scratch) / "demo"
        if report_dir is not None:
            from xdg_filter.html_report import report_dir_problem

            problem = report_dir_problem(report_dir, where / "database.db", where / "images")
            if problem:
                raise click.UsageError(problem)
        try:
            result = run_demo(
                where,
                seed=seed,
                scene_name=scene_name,
                known_answer=known_answer,
                progress=say,
                show_progress=not quiet,
                report_dir=report_dir,
            )
        except XdgFilterError as err:
            fail(err)
        except KeyboardInterrupt:
            left = (
                f"{folder} holds a partial demo: remove it before building the demo there again"
                if folder is not None
                else "the temporary demo folder was removed"
            )
            fail(Interrupted(f"interrupted; {left}"))
        if not quiet:
            click.echo(result.report.summary(), err=True)
        indent = "\n" + " " * 22
        click.echo(
            f"demo: {len(result.scene.images)} images, {len(result.scene.pairs)} verified pairs, "
            f"{len(result.scene.doppelganger_pairs)} of them doppelgangers (from the renderer)\n"
            f"  unfiltered mapping: {result.unfiltered.summary().replace(chr(10), indent)}\n"
            f"  filtered mapping:   {result.filtered.summary().replace(chr(10), indent)}",
            err=True,
        )
        if as_json:
            click.echo(json.dumps(result.report.to_json(), indent=2))
    if not result.repaired:
        click.echo(
            f"demo: the filtered scene is not correct; {not_repaired_hint(scene_name, known_answer, result.unfiltered.folded)}",
            err=True,
        )
        sys.exit(1)
    click.echo(
        "demo: repaired: the fold is gone"
        + (f"; files in {folder}" if folder else "")
        + (f"; report: {report_dir / 'index.html'}" if report_dir else ""),
        err=True,
    )


@click.command("weights")
@click.option(
    "--weights",
    type=click.Path(path_type=Path),
    help="Check this checkpoint instead of the default search (exit 11 if it does not load).",
)
@click.option(
    "--download",
    is_flag=True,
    help="Download xdg.pth from the Hugging Face hub into the user cache (needs network and `pip install huggingface_hub`).",
)
def weights_command(weights, download) -> None:
    """Where the XDG weights are looked for, what was found, and how to get them.

    Order: --weights PATH, then $XDG_FILTER_WEIGHTS, then ~/.cache/xdg-filter/xdg.pth.
    Exits 11 when the file named by --weights or the variable is missing or does not load.
    """
    from xdg_filter.weights import describe_weights, download_weights

    try:
        if download:
            path = download_weights()
            click.echo(f"xdg-filter: downloaded {path}", err=True)
        click.echo(describe_weights(weights))
    except XdgFilterError as err:
        fail(err)


def not_repaired_hint(scene_name: str, known_answer: bool, folded_unfiltered: bool) -> str:
    """What to make of a demo the filter did not repair: a known limit of the weight-free
    scorer on a scene that folded, or a bug to report (the known answer failing, or a scene
    that did not fold unfiltered)."""
    if known_answer or not folded_unfiltered:
        return "please report this"
    if scene_name == "symmetric":
        return (
            "a known limit on some seeds: the weight-free scorer repairs most near-symmetric "
            "boxes on a plain table, not all (README, Status and limits)"
        )
    if scene_name == "duplicates":
        return (
            "a known limit on some seeds: the weight-free scorer repairs most duplicated boxes, "
            "not all (README, Status and limits)"
        )
    return "please report this"
