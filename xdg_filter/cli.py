"""The command line: parse options, call the pipeline, print. Nothing else lives here."""

from __future__ import annotations

import dataclasses
import json
import signal
from pathlib import Path

import click

from xdg_filter import __version__
from xdg_filter.cli_common import fail
from xdg_filter.cli_evaluate import evaluate
from xdg_filter.cli_extras import demo_command, weights_command
from xdg_filter.cli_options import (
    PATH,
    DatabasePath,
    fill,
    images_option,
    json_option,
    min_inliers_option,
    not_zero_threads,
    scorer_option,
    threshold_option,
    xdg_model_options,
)
from xdg_filter.cli_report import report_command
from xdg_filter.cli_train import train
from xdg_filter.colmap.edit import RemoveMode, commit_mark, interrupted_after
from xdg_filter.colmap.mapping import MAPPERS
from xdg_filter.defaults import COMPILE_MIN_PAIRS, DEFAULT_LOCK_TIMEOUT, DEFAULT_THRESHOLD
from xdg_filter.distributed import DistributedScorer, Worker
from xdg_filter.errors import (
    Interrupted,
    MappingError,
    XdgFilterError,
    clip_words,
    exit_code_table,
)
from xdg_filter.evaluate.sweep import format_sweep_table
from xdg_filter.faults import pause_point
from xdg_filter.launch import from_environment
from xdg_filter.pipeline import (
    FilterOptions,
    run,
    score_read_only,
    score_shard,
    sweep,
    undo,
)
from xdg_filter.scorers import ScorerOptions, make_scorer
from xdg_filter.scorers.shard import ShardSpec

FILTER_HELP = f"""Remove doppelganger pairs from a COLMAP database before mapping.

\b
  xdg-filter database.db --images images/              score, neutralise, summary
  xdg-filter database.db --images images/ --then-map   ... then map and report models
  xdg-filter database.db --images images/ --dry-run    score and report, change nothing
  xdg-filter database.db --undo                        restore the pairs of the last run
  xdg-filter demo                                      the built-in demo scene, end to end

Candidates are verified pairs with at least --min-inliers inliers. A candidate is removed iff
its p(match) < --threshold (default {DEFAULT_THRESHOLD}): a HIGHER threshold removes MORE pairs.
Before the database changes, every row that will change is written to an undo log beside it
(DATABASE.xdg-undo.sqlite); the edit itself is atomic.

Every path the run writes is checked before anything is scored: none may be the database,
its -wal/-shm/-journal, the undo log or the score store, and --output replaces only model
folders that xdg-filter wrote itself (--overwrite for others).

The summary goes to stderr; --json prints one JSON object on stdout. Exit codes:

\b
{exit_code_table()}

Other commands: demo, report, evaluate pairs, evaluate model, weights, train
(`xdg-filter COMMAND --help`).
"""


DATABASE_KEY = "xdg_filter.database"  # click's meta (shared by nested contexts): the filter's
CONSOLE = {"script": False}  # run as the console script (run_cli), not main() from a program


class FilterGroup(click.Group):
    """``xdg-filter DATABASE ...`` runs the filter; ``xdg-filter demo ...`` a subcommand."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h", "--version"):
            args = ["filter", *args]
        return super().parse_args(ctx, args)

    def format_help(self, ctx, formatter):
        self.commands["filter"].format_help(ctx, formatter)

    def invoke(self, ctx):
        try:
            from_environment()  # torchrun's variables, once, before any command reads them
        except XdgFilterError as err:
            fail(err)
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            # The filter says what an interrupt left itself; the other commands (demo,
            # evaluate, train, report, weights) got click's "Aborted!" and exit 1. One that
            # lands after the filter's own handler (its summary printed) says what committed.
            database = ctx.meta.get(DATABASE_KEY)
            message = "interrupted"
            fail(
                Interrupted(
                    message if database is None else interrupted_after(0, database, message)
                )
            )
        finally:
            # The exit status is decided (the command returned, or failed with its code): a
            # Ctrl-C or SIGTERM from here to the end of the process must not change it.
            # Ignored, not handled: CPython puts a Python handler back to the default when it
            # shuts down, and a signal then ended a successful run by SIGTERM (exit 143).
            # Only in the console script: a program calling main() keeps its own handlers.
            if CONSOLE["script"]:
                ignore_interrupts()
                pause_point("after-command")  # a test signals the process here


def run_cli() -> None:
    """The console script (and ``python -m xdg_filter``): the command, then an exit that a
    Ctrl-C cannot turn into a failure. Once the command has decided its exit status, an
    interrupt during interpreter shutdown printed a traceback from torch's finalisers, or
    ended the process by SIGINT or SIGTERM after a run that had succeeded (CPython sets a
    Python handler back to the default as it shuts down); now both are ignored from the moment
    the command returns or fails (:class:`FilterGroup`), and the process ends with its status.

    SIGTERM (``kill``, ``timeout``, a scheduler cancelling the job) is handled as a Ctrl-C:
    pycolmap's logging library dumped a C++ stack trace for it and left the scorer's private
    copies behind in the temporary folder; now the run stops at the next check (pycolmap's
    mapper checks while it works), cleans up, and says exactly what had committed (exit 130).
    """
    terminate_as_interrupt()
    CONSOLE["script"] = True
    try:
        main()
    finally:
        ignore_interrupts()  # as FilterGroup.invoke does, for a usage error before any command


def ignore_interrupts() -> None:
    """SIGINT and SIGTERM are ignored from now on: the run's exit status is decided."""
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def terminate_as_interrupt() -> None:
    """SIGTERM raises KeyboardInterrupt from now on (after pycolmap's import, which installs
    its logging library's handler at the C level)."""
    signal.signal(signal.SIGTERM, _terminated)


def _terminated(signum, frame) -> None:
    raise KeyboardInterrupt  # the interrupt paths say what had committed and clean up


@click.group(cls=FilterGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="xdg-filter")
def main() -> None:
    pass


@main.command("filter", help=FILTER_HELP, context_settings={"max_content_width": 100})
@click.argument("database", type=DatabasePath())
@images_option()
@scorer_option()
@click.option(
    "--scores",
    multiple=True,
    type=PATH,
    help="Apply scores computed elsewhere (TSV: image1 image2 p_match [inliers pair_id]). Repeatable; implies --scorer file.",
)
@threshold_option()
@min_inliers_option()
@click.option(
    "--remove-mode",
    type=click.Choice([m.value for m in RemoveMode]),
    default="tombstone",
    show_default=True,
    help="tombstone: empty the pair's two-view geometry (DEGENERATE, 0 inliers) and keep its matches, so neither mapper uses it and a re-run COLMAP matcher does not bring it back. delete: delete the two_view_geometries row, as the Doppelgangers tools do (a re-run matcher restores it).",
)
@click.option(
    "--delete-matches",
    is_flag=True,
    help="With --remove-mode delete: also delete the raw matches rows.",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Score and report; the database file stays byte-identical. With --undo: say what would be restored.",
)
@click.option(
    "--undo",
    "do_undo",
    is_flag=True,
    help="Restore the pairs removed by the latest run on DATABASE, byte for byte. Runs stack: repeat to undo earlier runs.",
)
@click.option(
    "--force", is_flag=True, help="With --undo: restore even pairs that changed after that run."
)
@click.option(
    "--scores-out",
    type=PATH,
    help="Write every scored pair as TSV (image1 image2 p_match inliers pair_id).",
)
@click.option(
    "--pairs-out",
    metavar="PREFIX",
    help="Write PREFIX.kept.txt and PREFIX.removed.txt, one 'name0 name1' line per candidate (hloc / colmap matches_importer format).",
)
@click.option(
    "--graph-png",
    type=PATH,
    help="Draw the match graph (.png or .jpg): kept pairs grey, removed pairs red, components after filtering coloured.",
)
@click.option(
    "--sweep",
    "do_sweep",
    is_flag=True,
    help="Print, for thresholds 0.05 ... 0.95, how many pairs would be removed and the components left; edits nothing.",
)
@click.option(
    "--then-map",
    is_flag=True,
    help="Then map the filtered database with pycolmap and report the models.",
)
@click.option(
    "--output",
    type=PATH,
    help="Where --then-map writes models (OUTPUT/0, OUTPUT/1, ...). Default: sparse-xdg/ next to the database.",
)
@click.option(
    "--overwrite",
    is_flag=True,
    help="With --then-map: replace numbered model folders in --output that xdg-filter did not write (by default it refuses; its own earlier models are always replaced, nothing else is touched).",
)
@click.option(
    "--mapper",
    type=click.Choice(MAPPERS),
    default="incremental",
    show_default=True,
    help="incremental: pycolmap.incremental_mapping; global: pycolmap.global_mapping (GLOMAP).",
)
@click.option(
    "--compare",
    is_flag=True,
    help="With --then-map: also map the unfiltered graph (on a temporary copy) and show both.",
)
@click.option(
    "--num-threads",
    type=int,
    default=-1,
    show_default=True,
    help="With --then-map / --compare: mapper threads (-1: all cores; 1: the same model on every run).",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Mapper random seed; with --num-threads 1 the model is the same on every run (the multi-threaded mapper is not bit-reproducible).",
)
@click.option(
    "--scorer-threads",
    type=click.IntRange(-1),
    callback=not_zero_threads,
    default=1,
    show_default=True,
    help="Conflict scorer (and auto without weights): threads of its private mappings. 1 gives the same scores on every run; more (-1: all cores) maps large collections faster, but the scores can then differ between runs.",
)
@xdg_model_options
@click.option(
    "--cache-mem",
    type=click.IntRange(1),
    metavar="BYTES",
    help="XDG: memory bound of the per-image prefix cache (default: a quarter of the free memory).",
)
@click.option(
    "--no-score-cache",
    is_flag=True,
    help="XDG: do not read or write the resumable score store (DATABASE.xdg-scores.sqlite).",
)
@click.option(
    "--score-cache",
    type=PATH,
    help="XDG: where the resumable score store lives (default: beside the database). An interrupted run resumes from it; a changed image or model invalidates exactly its entries.",
)
@click.option(
    "--compile/--no-compile",
    default=None,
    help="XDG: torch.compile the pair pass (about half a minute to compile, then faster per pair). Default: compile in bf16 on the CPU for runs of at least "
    f"{COMPILE_MIN_PAIRS} pairs when a C++ compiler is found; falls back to eager with a warning if compiling fails.",
)
@click.option(
    "--decode-workers", type=click.IntRange(1), help="XDG: image decoding threads (default 4)."
)
@click.option(
    "--skip-unreadable",
    is_flag=True,
    help="Keep pairs whose images cannot be read (listed in the report) instead of stopping.",
)
@click.option(
    "--shard",
    metavar="K/N",
    help="Score only slice K of N of the candidates into --scores-out (for job arrays); apply all slices later with --scores a.tsv --scores b.tsv ...",
)
@click.option(
    "--lock-timeout",
    type=click.FloatRange(0),
    default=DEFAULT_LOCK_TIMEOUT,
    show_default=True,
    help="Seconds to wait for another process's write lock.",
)
@click.option(
    "--report",
    type=PATH,
    metavar="REPORT_DIR",
    help="Write an offline HTML report of every decision (REPORT_DIR/index.html, with the pairs drawn); works with --dry-run, --then-map, --compare and --sweep. `xdg-filter report` rebuilds it later.",
)
@json_option(help="Print the report as one JSON object on stdout.")
@click.option("--verbose", "-v", is_flag=True, help="Show COLMAP's own logs.")
@click.option(
    "--quiet", "-q", is_flag=True, help="No summary on stderr (errors and warnings still print)."
)
def filter_command(database, **kw) -> None:
    """Parse, then hand over to the handler of the mode asked for."""
    quiet, as_json = kw.pop("quiet"), kw.pop("as_json")
    mark = commit_mark()
    click.get_current_context().meta[DATABASE_KEY] = database  # for FilterGroup.invoke
    check_usage(kw)
    try:
        if kw["do_undo"]:
            undo_handler(database, kw, quiet=quiet, as_json=as_json)
            return
        options = fill(
            FilterOptions,
            kw,
            database=database,
            progress=not quiet,
            reads=tuple(Path(p) for p in kw["scores"]),
            score_store=None if kw["no_score_cache"] else kw["score_cache"],
        )
        scorer_options = fill(ScorerOptions, kw)
        if kw["shard"]:
            shard_handler(options, kw["scorer"], scorer_options, kw["shard"], quiet=quiet)
            return
        worker = Worker.from_env()
        if worker is None:
            scored_handler(options, kw, scorer_options, None, quiet=quiet, as_json=as_json)
            return
        worker.init()
        try:
            scored_handler(options, kw, scorer_options, worker, quiet=quiet, as_json=as_json)
        finally:
            worker.close()
    except XdgFilterError as err:
        fail(err)
    except KeyboardInterrupt:
        # run() says what the edit did once it has begun; a bare Ctrl-C comes from before it,
        # or after a commit this process made (printing the summary, say): it says which.
        unchanged = "interrupted before the edit: the database is unchanged"
        fail(Interrupted(interrupted_after(mark, database, unchanged)))


def scored_handler(options, kw, scorer_options, worker, *, quiet: bool, as_json: bool) -> None:
    """A run that scores here: a filter run or a sweep, alone or as one torchrun worker."""
    if worker is not None and scorer_options.device == "auto":
        scorer_options.device = worker.device

    def make():
        scorer = make_scorer(kw["scorer"], scorer_options)
        return scorer if worker is None else DistributedScorer(scorer, worker)

    if worker is not None and worker.rank != 0:
        score_read_only(options, make)  # rank 0 alone decides, edits, maps and reports
    elif kw["do_sweep"]:
        sweep_handler(options, make, quiet=quiet, as_json=as_json)
    else:
        filter_handler(options, make, quiet=quiet, as_json=as_json)


def filter_handler(options: FilterOptions, make, *, quiet: bool, as_json: bool) -> None:
    """The filter run itself: score, decide, edit, map; print the summary and JSON."""
    say = (lambda m: None) if quiet else (lambda m: click.echo(f"xdg-filter: {m}", err=True))
    report = run(options, make, progress=say)
    pause_point("before-summary")
    if not quiet:
        click.echo(report.summary(), err=True)
    else:
        for warning in report.warnings:
            click.echo(f"xdg-filter: warning: {clip_words(warning)}", err=True)
    if as_json:
        click.echo(json.dumps(report.to_json(), indent=2))
    if report.mapping_error:
        fail(MappingError(report.mapping_error))


def sweep_handler(options: FilterOptions, make, *, quiet: bool, as_json: bool) -> None:
    if options.report is not None:
        # One scoring pass serves the table and the HTML report (a dry run: nothing edited);
        # the run keeps the sweep its report drew.
        report = run(dataclasses.replace(options, dry_run=True, then_map=False), make)
        scorer_name, rows = report.scorer, report.sweep_rows
    else:
        scorer_name, rows = sweep(options, make)
    if not quiet:
        click.echo(
            f"xdg-filter: {options.database} ({scorer_name}): what each threshold would remove",
            err=True,
        )
        click.echo(format_sweep_table(rows), err=True)
    if as_json:
        payload = {
            "database": str(options.database),
            "scorer": scorer_name,
            "min_inliers": options.min_inliers,
            "sweep": [r.to_json() for r in rows],
        }
        click.echo(json.dumps(payload, indent=2))


def shard_handler(options, scorer_name, scorer_options, text: str, *, quiet: bool) -> None:
    shard = ShardSpec.parse(text)
    scorer = make_scorer(scorer_name, scorer_options)
    count = score_shard(options, scorer, shard, options.scores_out)
    if not quiet:
        click.echo(
            f"xdg-filter: shard {text}: {count} pairs scored into {options.scores_out}", err=True
        )


def undo_handler(database: Path, kw: dict, *, quiet: bool, as_json: bool) -> None:
    result = undo(
        database, force=kw["force"], dry_run=kw["dry_run"], lock_timeout=kw["lock_timeout"]
    )
    pause_point("before-summary")
    payload = {
        "database": str(database),
        "undone_run": result.run_id,
        "pairs_restored": 0 if result.dry_run else result.pairs,
        "remove_mode": result.remove_mode,
        "runs_left": result.runs_left,
        "undo_log": str(result.undo_log),
    }
    if result.dry_run:
        payload["dry_run"] = True
        payload["pairs_to_restore"] = result.pairs
    if not quiet:
        if result.dry_run:
            text = (
                f"xdg-filter: --dry-run: would restore {result.pairs} pair(s) of run "
                f"{result.run_id} ({result.remove_mode}) in {database}; nothing was changed"
            )
        else:
            text = (
                f"xdg-filter: restored {result.pairs} pair(s) of run {result.run_id} "
                f"({result.remove_mode}) in {database}; {result.runs_left} earlier run(s) "
                "left to undo"
            )
        click.echo(text + (f" ({result.note})" if result.note else ""), err=True)
    if as_json:
        click.echo(json.dumps(payload, indent=2))


def check_usage(kw: dict) -> None:
    def usage(message: str) -> None:
        raise click.UsageError(message)

    if kw["delete_matches"] and kw["remove_mode"] != "delete":
        usage("--delete-matches needs --remove-mode delete")
    if kw["compare"] and not kw["then_map"]:
        usage("--compare needs --then-map")
    if kw["do_sweep"] and (kw["do_undo"] or kw["then_map"]):
        usage("--sweep only reports; it cannot be combined with --undo or --then-map")
    if kw["shard"] and not kw["scores_out"]:
        usage("--shard K/N writes its slice of the scores: give --scores-out FILE")
    if kw["shard"] and (kw["do_undo"] or kw["then_map"] or kw["do_sweep"] or kw["scores"]):
        usage(
            "--shard only scores a slice; it cannot be combined with --undo, --then-map, --sweep or --scores"
        )
    if Worker.from_env() is not None and (kw["shard"] or kw["do_undo"] or kw["do_sweep"]):
        usage(
            "under torchrun only the filter run itself is distributed; run --shard, --undo and --sweep in one process"
        )
    if kw["force"] and not kw["do_undo"]:
        usage("--force only applies to --undo")
    if kw["report"] is not None and (kw["do_undo"] or kw["shard"]):
        usage("--report shows a filter run; it cannot be combined with --undo or --shard")
    if kw["overwrite"] and not kw["then_map"]:
        usage("--overwrite only applies to --then-map (the model folders in --output)")
    if kw["do_undo"] and (kw["then_map"] or kw["scores_out"] or kw["pairs_out"] or kw["graph_png"]):
        usage("--undo restores the database only; it writes no outputs and maps nothing")
    # --scores makes auto the file scorer (with conflict they are refused as they are without).
    scorer = "file" if kw["scores"] and kw["scorer"] == "auto" else kw["scorer"]
    if kw["scorer_threads"] != 1 and scorer in ("geometric", "xdg", "file"):
        usage(
            f"--scorer-threads sets the threads of the conflict scorer's own mappings "
            f"(--scorer conflict, or auto without weights); --scorer {scorer} maps nothing"
        )
    if kw["resolution"] % 14:
        usage(f"--resolution must be a multiple of 14 (the ViT patch size), got {kw['resolution']}")


main.add_command(evaluate)
main.add_command(train)
main.add_command(demo_command)
main.add_command(weights_command)
main.add_command(report_command)


if __name__ == "__main__":
    main()
