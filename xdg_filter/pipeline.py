"""One filter run, in order, and the runs that only read (sweep, shard, torchrun ranks), undo.

:func:`run` chains the steps of :mod:`xdg_filter.steps` and builds the
:class:`~xdg_filter.report.Report` once, at the end, from what they returned. Nothing here
parses options or prints; the CLI does that.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.colmap.edit import (
    EditInterrupted,
    EditResult,
    commit_mark,
    interrupted_after,
    interrupted_edit,
    undo_latest,
)
from xdg_filter.colmap.mapping import copy_database
from xdg_filter.defaults import DEFAULT_LOCK_TIMEOUT
from xdg_filter.errors import Interrupted, ScoresError
from xdg_filter.outputs import Output, check_outputs, protected_files
from xdg_filter.report import Report
from xdg_filter.scorers.base import Scorer
from xdg_filter.scorers.file import format_scores
from xdg_filter.steps import (
    FilterOptions,
    Mapped,
    ScorerOrFactory,
    check_run_outputs,
    check_scores,
    decide,
    edit_database,
    list_candidates,
    map_models,
    score,
    write_outputs,
)

# -- the run ---------------------------------------------------------------------------------


def run(
    options: FilterOptions,
    scorer: ScorerOrFactory,
    *,
    progress: Callable[[str], None] = lambda message: None,
) -> Report:
    """Score the candidates of ``options.database`` and neutralise those below the threshold.

    ``scorer`` may be a factory, so that an expensive model is only built once the database
    and every output path have been checked. Raises :class:`~xdg_filter.errors.Interrupted`
    on Ctrl-C with a message that says exactly whether the edit had committed.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    edit = None
    mark = commit_mark()
    try:
        check_run_outputs(options)
        listed = list_candidates(options)
        timings["list"] = time.perf_counter() - clock

        clock = time.perf_counter()
        progress(f"scoring {len(listed.listing.candidates)} candidate pairs")
        scored = score(options, scorer, listed)
        timings["score"] = time.perf_counter() - clock

        decision = decide(listed, scored.scores.p_match, options.threshold)
        outputs, output_warnings = write_outputs(options, listed, scored.scores.p_match, decision)

        with tempfile.TemporaryDirectory(prefix="xdg-filter-") as workdir:
            unfiltered_copy = None
            if options.then_map and (options.compare or options.dry_run):
                unfiltered_copy = Path(workdir) / "unfiltered.db"
                copy_database(options.database, unfiltered_copy)

            clock = time.perf_counter()
            edit = edit_database(options, scored, decision)
            timings["edit"] = time.perf_counter() - clock

            mapped = Mapped()
            if options.then_map:
                mapped = map_models(
                    options,
                    decision,
                    scored.scores.p_match,
                    unfiltered_copy,
                    len(listed.image_names),
                    progress,
                )
                timings["map"] = mapped.seconds
    except EditInterrupted as err:
        raise Interrupted(str(err)) from None
    except KeyboardInterrupt:
        raise Interrupted(interrupted_message(options, edit, mark)) from None

    warnings = [*scored.scores.warnings, *decision.warnings, *output_warnings, *mapped.warnings]
    if listed.note:
        warnings.append(listed.note)
    if edit is not None and (links := hard_links(options.database)) > 1:
        warnings.append(
            f"{options.database} has {links} hard links (names): its undo log "
            f"{edit.undo_log} is named after this one, so undo through this name; a run "
            "through another name keeps a log of its own"
        )
    report = Report(
        database=options.database,
        scorer=scored.scorer,
        threshold=options.threshold,
        min_inliers=options.min_inliers,
        dry_run=options.dry_run,
        remove_mode=options.remove_mode.value,
        delete_matches=options.delete_matches,
        listing=listed.listing,
        p_match=scored.scores.p_match,
        unscored=scored.scores.unscored,
        removed=decision.removed,
        image_names=listed.image_names,
        components_before=decision.components_before,
        components_after=decision.components_after,
        edit=edit,
        mapping=mapped.mapping,
        mapping_unfiltered=mapped.unfiltered,
        outputs=outputs,
        warnings=warnings,
        timings=timings,
        scorer_note=scored.note,
        scorer_details=scored.details,
        mapping_error=mapped.error,
    )
    if options.report is not None:
        try:
            write_html_report(report, options.images, Path(options.report))
        except KeyboardInterrupt:
            raise Interrupted(interrupted_message(options, edit, mark)) from None
    return report


def hard_links(path: Path) -> int:
    try:
        return os.stat(path).st_nlink
    except OSError:
        return 1


def write_html_report(report: Report, images: Path | None, folder: Path) -> None:
    """The offline HTML report, last: a failure to write it is a warning, the run stands."""
    from xdg_filter.html_report import sweep_of_report, write_report

    report.outputs["report"] = str(folder / "index.html")
    report.sweep_rows = sweep_of_report(report)
    try:
        write_report(report, images, folder, sweep_rows=report.sweep_rows)
    except OSError as err:
        del report.outputs["report"]
        report.warnings.append(f"the HTML report could not be written to {folder}: {err}")
    except Exception as err:  # after the edit: the summary and the undo command must print
        del report.outputs["report"]
        report.warnings.append(
            f"the HTML report could not be written to {folder} (an internal error, please "
            f"report it: {type(err).__name__}: {err}); the run itself stands"
        )


def interrupted_message(options: FilterOptions, edit: EditResult | None, mark: int = 0) -> str:
    if edit is not None:
        return str(interrupted_edit(options.database, edit))
    if options.dry_run:
        otherwise = "interrupted: a dry run, nothing was changed"
    else:
        otherwise = "interrupted before the edit: the database is unchanged"
    return interrupted_after(mark, options.database, otherwise)  # a commit not yet handed back


# -- the read-only runs: sweep, shard, torchrun ranks ----------------------------------------


def score_read_only(options: FilterOptions, scorer: ScorerOrFactory):
    """List and score the candidates without opening the database for writing.

    Returns (scorer name, listing, image_names, scores). For --sweep, --shard and the
    torchrun ranks other than 0, which never edit.
    """
    read_only = dataclasses.replace(options, dry_run=True)
    listed = list_candidates(read_only)
    scored = score(read_only, scorer, listed, complete=False)
    return scored.scorer, listed.listing, listed.image_names, scored.scores


def sweep(options: FilterOptions, scorer: ScorerOrFactory, taus=None):
    """For tau over a grid: how many pairs would go, and the components left. No edit."""
    from xdg_filter.evaluate.sweep import DEFAULT_TAUS, sweep_thresholds

    name, listing, image_names, scores = score_read_only(options, scorer)
    check_scores(listing.candidates, scores.p_match, scores.unscored)
    scored = [c for c in listing.candidates if c.pair_id in scores.p_match]
    unscored = [c for c in listing.candidates if c.pair_id not in scores.p_match]
    return name, sweep_thresholds(
        list(image_names),
        [(c.image_id1, c.image_id2) for c in scored],
        [scores.p_match[c.pair_id] for c in scored],
        taus=DEFAULT_TAUS if taus is None else taus,
        always_kept=[(c.image_id1, c.image_id2) for c in unscored],
    )


def score_shard(options: FilterOptions, scorer: Scorer, shard, scores_out: Path) -> int:
    """Score shard K/N of the candidates into ``scores_out``; returns the pairs written.

    The file's first line records the shard and the candidate set, so that applying the
    merged shards detects a missing, doubled or stale slice.
    """
    from xdg_filter.outputs import write_atomic
    from xdg_filter.scorers.shard import ShardScorer

    check_outputs(
        [Output("--scores-out", Path(scores_out))],
        protected_files(options.database, None, options.reads),
    )
    shard_scorer = ShardScorer(scorer, shard)
    _, listing, _, scores = score_read_only(options, shard_scorer)
    if scores.unscored:
        raise ScoresError(
            f"{len(scores.unscored)} pair(s) of this shard could not be scored "
            f"({next(iter(scores.unscored.values()))}); a shard file must be complete"
        )
    text = format_scores(
        listing.candidates, scores.p_match, comment=shard.header(listing.candidates)
    )
    write_atomic(scores_out, text, option="--scores-out")
    return sum(1 for c in listing.candidates if c.pair_id in scores.p_match)


def undo(
    database: Path,
    *,
    force: bool = False,
    dry_run: bool = False,
    lock_timeout: float = DEFAULT_LOCK_TIMEOUT,
):
    """Restore the pairs of the latest run on ``database`` (``dry_run``: only say which)."""
    with ColmapDatabase.open(database, writable=not dry_run, lock_timeout=lock_timeout) as db:
        try:
            return undo_latest(db, force=force)
        except EditInterrupted as err:
            raise Interrupted(str(err)) from None


__all__ = [
    "FilterOptions",
    "run",
    "score_read_only",
    "score_shard",
    "sweep",
    "undo",
]
