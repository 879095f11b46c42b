"""The report of the latest run, recovered without scoring: ``xdg-filter report``.

What each fact comes from:

- images, candidate pairs: the database (read-only), plus the pairs the run removed, which
  are no longer candidates there (their rows are in the undo log as they were);
- the removed pairs, their p(match), the scorer, tau, --min-inliers, the remove mode: the
  latest applied run of the undo log (``DATABASE.xdg-undo.sqlite``);
- the p(match) of the kept pairs: the run's record in the undo log (every scorer's, since
  the log keeps them), else the XDG score store (``DATABASE.xdg-scores.sqlite``) when there is
  one; the page says where they came from, or that they are not known;
- models: the numbered model folders of ``--then-map`` (``sparse-xdg/`` beside the database
  and ``sparse-xdg-unfiltered/``), or the folders given.

What it cannot recover (timings, --scores-out and other outputs, unscored pairs and their
reasons, the scorer's note) is listed in :attr:`Rebuilt.notes`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from xdg_filter.colmap.database import (
    CandidatePair,
    ColmapDatabase,
    PairListing,
    pair_id_to_image_pair,
)
from xdg_filter.colmap.edit import EditResult, undo_log_path
from xdg_filter.colmap.mapping import MappingResult, ModelSummary
from xdg_filter.defaults import DEFAULT_MIN_INLIERS, DEFAULT_THRESHOLD
from xdg_filter.errors import DatabaseError
from xdg_filter.graph import connected_components, split_warnings
from xdg_filter.html_report.sources import (
    count_runs,
    latest_applied_run,
    saved_geometries,
    stored_scores,
)
from xdg_filter.report import Report


@dataclass
class Rebuilt:
    report: Report
    notes: list[str] = field(default_factory=list)  # what could not be recovered, and why


def rebuild_report(
    database: Path,
    *,
    images: Path | None = None,
    score_store: Path | None = None,
    models: Path | None = None,
    models_unfiltered: Path | None = None,
) -> Rebuilt:
    """Recover the :class:`~xdg_filter.report.Report` of the latest applied run on ``database``."""
    from xdg_filter.engine.score_store import file_fingerprint, store_path_for

    database = Path(database)
    log = undo_log_path(database)
    notes = []
    run = latest_applied_run(log)
    min_inliers = (
        DEFAULT_MIN_INLIERS if run is None else run.info.get("min_inliers", DEFAULT_MIN_INLIERS)
    )
    with ColmapDatabase.open(database, writable=False) as db:
        image_names = db.image_names()
        listing = db.list_pairs(min_inliers)
        num_matches = dict(db.connection.execute("SELECT pair_id, rows FROM matches"))

    removed: list[CandidatePair] = []
    p_match: dict[int, float] = {}
    edit = None
    if run is None:
        runs = count_runs(log)
        notes.append(
            f"no applied run in {log}: nothing is removed now"
            + (f" ({runs.get('undone', 0)} run(s) undone)" if runs else " (no undo log)")
            + "; the page shows the database as it is, and no score is known"
        )
        threshold, scorer = DEFAULT_THRESHOLD, "unknown"
        mode, tables = "tombstone", ("two_view_geometries",)
    else:
        threshold = float(run.info.get("threshold", DEFAULT_THRESHOLD))
        scorer = str(run.info.get("scorer", "unknown"))
        mode, tables = run.remove_mode, run.tables
        saved = saved_geometries(log, run.run_id, run.removed)
        foreign = [
            pair_id
            for pair_id, (name1, name2, _, _) in run.removed.items()
            if tuple(image_names.get(i) for i in pair_id_to_image_pair(pair_id)) != (name1, name2)
        ]
        if foreign:
            raise DatabaseError(
                f"{database}: its images do not match the undo log {log} (pair_id {foreign[0]}); "
                "is this the database the filter ran on?"
            )
        for pair_id, (name1, name2, inliers, p) in sorted(run.removed.items()):
            row = saved.get(pair_id, {})
            removed.append(
                CandidatePair(
                    pair_id,
                    *pair_id_to_image_pair(pair_id),
                    name1,
                    name2,
                    num_matches.get(pair_id, 0),
                    inliers,
                    row.get("config", 0),
                )
            )
            if p is not None:
                p_match[pair_id] = p
        edit = EditResult(run.run_id, log, len(removed))
    removed_ids = {c.pair_id for c in removed}
    back = [c for c in listing.candidates if c.pair_id in removed_ids]
    if back:
        notes.append(
            f"{len(back)} pair(s) that run {run.run_id} removed are verified again in the "
            "database now (re-matched since?); they are shown as removed"
        )
    candidates = sorted(
        [c for c in listing.candidates if c.pair_id not in removed_ids] + removed,
        key=lambda c: c.pair_id,
    )
    tombstones = len(removed) - len(back) if mode == "tombstone" else 0
    listing = PairListing(
        candidates, listing.below_min_inliers, listing.unverified - tombstones, listing.matched_only
    )

    kept = [c for c in candidates if c.pair_id not in removed_ids]
    missing = recovered_from_run(run, kept, p_match, notes)
    store = Path(score_store) if score_store is not None else store_path_for(database)
    fingerprints = None
    if missing and images is not None and store.is_file():
        fingerprints = {
            name: file_fingerprint(images / name)
            for name in image_names.values()
            if (images / name).is_file()
        }
    found = None
    if missing:
        found = stored_scores(store, {n: i for i, n in image_names.items()}, fingerprints, p_match)
    if found is not None:
        recovered = {
            c.pair_id: found.p_match[c.pair_id]
            for c in kept
            if c.pair_id in found.p_match and c.pair_id not in p_match
        }
        p_match.update(recovered)
        below = sum(1 for k in recovered if recovered[k] < threshold)
        notes.append(
            f"p(match) of {len(recovered)} of {len(kept)} kept pairs from the score store {store}"
            f" (model {found.model[:12]}, resolution {found.resolution}"
            + (
                f"; {found.others} other model/resolution set(s) in it ignored"
                if found.others
                else ""
            )
            + ")"
            + (
                f"; {below} of them are below \u03c4 now (scored again after the run?)"
                if below
                else ""
            )
        )
        missing -= len(recovered)
    if missing and run is not None:
        notes.append(
            f"p(match) of {missing} kept pair(s) is not recorded (in neither the run's undo log "
            f"record nor a score store of the {scorer} scorer): the histogram "
            "and the kept pairs near \u03c4 show only what is known, and there is no \u03c4 sweep "
            "(write --report during the run to have them all)"
        )
    notes.append(
        "not recovered: timings, the outputs the run wrote (--scores-out, --pairs-out, ...), "
        "unscored pairs and their reasons, the scorer's settings"
    )

    edges = [(c.image_id1, c.image_id2) for c in candidates]
    kept_edges = [(c.image_id1, c.image_id2) for c in kept]
    before = connected_components(list(image_names), edges)
    after = connected_components(list(image_names), kept_edges)
    report = Report(
        database=database,
        scorer=scorer,
        threshold=threshold,
        min_inliers=min_inliers,
        dry_run=False,
        remove_mode=mode,
        delete_matches="matches" in tables,
        listing=listing,
        p_match=p_match,
        unscored={},
        removed=removed,
        image_names=image_names,
        components_before=before,
        components_after=after,
        edit=edit,
        scorer_note="" if run is None else f"run {run.run_id} of {run.created}",
    )
    report.warnings.extend(split_warnings(before, after))
    default_models = database.parent / "sparse-xdg"
    for attribute, given, default in (
        ("mapping", models, default_models),
        (
            "mapping_unfiltered",
            models_unfiltered,
            default_models.with_name("sparse-xdg-unfiltered"),
        ),
    ):
        folder = given if given is not None else default
        summary = summarise_models(folder, len(image_names))
        if summary is not None:
            setattr(report, attribute, summary)
            notes.append(
                f"models read from {folder}"
                + (
                    ""
                    if given is not None
                    else " (where --then-map writes them; not checked to be this run's)"
                )
            )
        elif given is not None:
            notes.append(f"{given}: no COLMAP model found there")
    return Rebuilt(report, notes)


def summarise_models(folder: Path, images_total: int) -> MappingResult | None:
    """The numbered models in ``folder`` (``0/``, ``1/``, ...), or None if there are none."""
    from xdg_filter.evaluate.errors import EvaluationError
    from xdg_filter.evaluate.poses import read_models

    if not Path(folder).is_dir():
        return None
    try:
        models = read_models(folder)
    except EvaluationError:
        return None
    summaries = [ModelSummary.of(rec, path) for path, rec in models]
    summaries.sort(key=lambda m: -m.registered)
    return MappingResult("unknown", tuple(summaries), images_total, Path(folder), 0.0)


def recovered_from_run(run, kept: list[CandidatePair], p_match: dict, notes: list) -> int:
    """Put the kept pairs' p(match) that the run recorded in its undo log into ``p_match``;
    returns how many kept pairs are still without a score."""
    if run is None or run.kept is None:
        return len(kept)
    recovered = {c.pair_id: run.kept[c.pair_id] for c in kept if c.pair_id in run.kept}
    p_match.update(recovered)
    notes.append(
        f"p(match) of {len(recovered)} of {len(kept)} kept pairs from run {run.run_id}'s record "
        "in the undo log"
    )
    return len(kept) - len(recovered)
