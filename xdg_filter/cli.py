"""The command line: parse options, call the pipeline, print. Nothing else lives here."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from xdg_filter import __version__
from xdg_filter.cli_common import fail
from xdg_filter.cli_evaluate import evaluate
from xdg_filter.cli_extras import demo_command, weights_command
from xdg_filter.cli_train import train
from xdg_filter.colmap.edit import RemoveMode
from xdg_filter.colmap.mapping import MAPPERS
from xdg_filter.distributed import DistributedScorer, ShardSpec, Worker
from xdg_filter.errors import ExitCode, MappingError, XdgFilterError
from xdg_filter.evaluate.sweep import format_sweep_table
from xdg_filter.pipeline import (
    DEFAULT_MIN_INLIERS,
    DEFAULT_THRESHOLD,
    FilterOptions,
    run,
    score_read_only,
    score_shard,
    sweep,
    undo,
)
from xdg_filter.scorers import SCORER_NAMES, ScorerOptions, make_scorer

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

The summary goes to stderr; --json prints one JSON object on stdout. Exit codes: 0 done,
2 bad usage, 3 database missing, 4 not SQLite, 5 not a COLMAP database, 6 database locked,
7 read-only, 8 image problem, 9 score file problem, 10 undo refused, 11 weights, 12 mapper
failed, 130 interrupted (nothing is edited before the atomic edit step).

Other commands: demo, evaluate pairs, evaluate model, weights (`xdg-filter COMMAND --help`).
"""


class FilterGroup(click.Group):
    """``xdg-filter DATABASE ...`` runs the filter; ``xdg-filter demo ...`` a subcommand."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h", "--version"):
            args = ["filter", *args]
        return super().parse_args(ctx, args)

    def format_help(self, ctx, formatter):
        self.commands["filter"].format_help(ctx, formatter)


@click.group(cls=FilterGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="xdg-filter")
def main() -> None:
    pass


@main.command("filter", help=FILTER_HELP, context_settings={"max_content_width": 100})
@click.argument("database", type=click.Path(path_type=Path))
@click.option(
    "--images",
    type=click.Path(path_type=Path),
    help="The image folder of the database (COLMAP's --image_path); the XDG scorer reads the images.",
)
@click.option(
    "--scorer",
    type=click.Choice(SCORER_NAMES),
    default="auto",
    show_default=True,
    help="auto: --scores files when given, else XDG when its weights are found, else the weight-free geometric scorer (reads only the database).",
)
@click.option(
    "--scores",
    "scores",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Apply scores computed elsewhere (TSV: image1 image2 p_match [inliers pair_id]). Repeatable; implies --scorer file.",
)
@click.option(
    "--threshold",
    "-t",
    type=click.FloatRange(0, 1),
    default=DEFAULT_THRESHOLD,
    show_default=True,
    help="Remove a pair iff p(match) < THRESHOLD. Higher removes more.",
)
@click.option(
    "--min-inliers",
    type=click.IntRange(1),
    default=DEFAULT_MIN_INLIERS,
    show_default=True,
    help="Pairs with fewer verified inliers are counted, left untouched and never scored (the mapper's min_num_matches).",
)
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
    "--dry-run", is_flag=True, help="Score and report; the database file stays byte-identical."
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
    type=click.Path(path_type=Path),
    help="Write every scored pair as TSV (image1 image2 p_match inliers pair_id).",
)
@click.option(
    "--pairs-out",
    metavar="PREFIX",
    help="Write PREFIX.kept.txt and PREFIX.removed.txt, one 'name0 name1' line per candidate (hloc / colmap matches_importer format).",
)
@click.option(
    "--graph-png",
    type=click.Path(path_type=Path),
    help="Draw the match graph: kept pairs grey, removed pairs red, components after filtering coloured.",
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
    type=click.Path(path_type=Path),
    help="Where --then-map writes models (OUTPUT/0, OUTPUT/1, ...). Default: sparse-xdg/ next to the database.",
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
    "--num-threads", type=int, default=-1, show_default=True, help="Mapper threads (-1: all cores)."
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Mapper random seed, for reproducible models.",
)
@click.option(
    "--weights",
    type=click.Path(path_type=Path),
    help="XDG checkpoint (xdg.pth). Default: $XDG_FILTER_WEIGHTS, then ~/.cache/xdg-filter/xdg.pth.",
)
@click.option(
    "--device", default="auto", show_default=True, help="XDG device: auto, cpu, cuda, cuda:N."
)
@click.option(
    "--batch-size", type=click.IntRange(1), help="XDG pairs per forward pass (default: automatic)."
)
@click.option(
    "--resolution",
    type=click.IntRange(14),
    default=560,
    show_default=True,
    help="XDG input size (square, a multiple of 14).",
)
@click.option(
    "--dtype",
    type=click.Choice(["auto", "fp32", "bf16", "fp16"]),
    default="auto",
    show_default=True,
    help="XDG compute precision (auto: bf16 on CUDA from Ampere, fp16 before; bf16 on a CPU with AMX or AVX512-BF16, else fp32).",
)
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
    type=click.Path(path_type=Path),
    help="XDG: where the resumable score store lives (default: beside the database). An interrupted run resumes from it; a changed image or model invalidates exactly its entries.",
)
@click.option(
    "--compile",
    "compile_model",
    is_flag=True,
    help="XDG: torch.compile the pair pass (CUDA; slower start, faster steady state).",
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
    default=5.0,
    show_default=True,
    help="Seconds to wait for another process's write lock.",
)
@click.option(
    "--json", "as_json", is_flag=True, help="Print the report as one JSON object on stdout."
)
@click.option("--verbose", "-v", is_flag=True, help="Show COLMAP's own log lines.")
@click.option(
    "--quiet", "-q", is_flag=True, help="No summary on stderr (errors and warnings still print)."
)
def filter_command(database, **kw) -> None:
    quiet, as_json = kw.pop("quiet"), kw.pop("as_json")
    check_usage(kw)
    try:
        if kw["do_undo"]:
            result = undo(database, force=kw["force"], lock_timeout=kw["lock_timeout"])
            payload = {
                "database": str(database),
                "undone_run": result.run_id,
                "pairs_restored": result.pairs,
                "remove_mode": result.remove_mode,
                "runs_left": result.runs_left,
                "undo_log": str(result.undo_log),
            }
            if not quiet:
                click.echo(
                    f"xdg-filter: restored {result.pairs} pair(s) of run {result.run_id} "
                    f"({result.remove_mode}) in {database}; {result.runs_left} earlier run(s) "
                    "left to undo",
                    err=True,
                )
            if as_json:
                click.echo(json.dumps(payload, indent=2))
            return
        options = FilterOptions(
            database=database,
            images=kw["images"],
            threshold=kw["threshold"],
            min_inliers=kw["min_inliers"],
            remove_mode=kw["remove_mode"],
            delete_matches=kw["delete_matches"],
            dry_run=kw["dry_run"],
            scores_out=kw["scores_out"],
            pairs_out=kw["pairs_out"],
            graph_png=kw["graph_png"],
            then_map=kw["then_map"],
            output=kw["output"],
            mapper=kw["mapper"],
            compare=kw["compare"],
            num_threads=kw["num_threads"],
            seed=kw["seed"],
            verbose=kw["verbose"],
            progress=not quiet,
            lock_timeout=kw["lock_timeout"],
        )
        scorer_options = ScorerOptions(
            scores=kw["scores"],
            weights=kw["weights"],
            device=kw["device"],
            batch_size=kw["batch_size"],
            resolution=kw["resolution"],
            skip_unreadable=kw["skip_unreadable"],
            dtype=kw["dtype"],
            cache_mem=kw["cache_mem"],
            no_score_cache=kw["no_score_cache"],
            score_cache=kw["score_cache"],
            compile=kw["compile_model"],
            workers=kw["decode_workers"],
        )
        worker = Worker.from_env()
        if worker is not None:
            worker.init()
            if scorer_options.device == "auto":
                scorer_options.device = worker.device

        def make():
            scorer = make_scorer(kw["scorer"], scorer_options)
            return scorer if worker is None else DistributedScorer(scorer, worker)

        if kw["shard"]:
            shard = ShardSpec.parse(kw["shard"])
            count = score_shard(
                options, make_scorer(kw["scorer"], scorer_options), shard, kw["scores_out"]
            )
            if not quiet:
                click.echo(
                    f"xdg-filter: shard {kw['shard']}: {count} pairs scored into {kw['scores_out']}",
                    err=True,
                )
            return
        if worker is not None and worker.rank != 0:
            score_read_only(options, make)  # rank 0 alone decides, edits, maps and reports
            return
        if kw["do_sweep"]:
            scorer_name, rows = sweep(options, make)
            if not quiet:
                click.echo(
                    f"xdg-filter: {database} ({scorer_name}): what each threshold would remove",
                    err=True,
                )
                click.echo(format_sweep_table(rows), err=True)
            if as_json:
                payload = {
                    "database": str(database),
                    "scorer": scorer_name,
                    "min_inliers": options.min_inliers,
                }
                click.echo(json.dumps({**payload, "sweep": [r.to_json() for r in rows]}, indent=2))
            return
        report = run(
            options,
            make,
            progress=(lambda m: None)
            if quiet
            else (lambda m: click.echo(f"xdg-filter: {m}", err=True)),
        )
    except XdgFilterError as err:
        fail(err)
    except KeyboardInterrupt:
        click.echo("xdg-filter: interrupted; the database was not edited", err=True)
        sys.exit(int(ExitCode.INTERRUPTED))
    if not quiet:
        click.echo(report.summary(), err=True)
    elif report.warnings:
        for warning in report.warnings:
            click.echo(f"xdg-filter: warning: {warning}", err=True)
    if as_json:
        click.echo(json.dumps(report.to_json(), indent=2))
    if report.mapping_error:
        fail(MappingError(report.mapping_error))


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
    if kw["resolution"] % 14:
        usage(f"--resolution must be a multiple of 14 (the ViT patch size), got {kw['resolution']}")


main.add_command(evaluate)
main.add_command(train)
main.add_command(demo_command)
main.add_command(weights_command)


if __name__ == "__main__":
    main()
