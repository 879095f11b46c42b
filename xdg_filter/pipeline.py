"""One filter run, in order: database -> candidates -> scores -> decisions -> edit -> mapping.

Nothing here parses options or prints; the CLI does that. Each step is a call into the room
that owns it, and the results flow one way into the :class:`~xdg_filter.report.Report`.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from xdg_filter.colmap.database import CandidatePair, ColmapDatabase
from xdg_filter.colmap.edit import RemoveMode, apply_edit, undo_latest
from xdg_filter.colmap.mapping import MappingResult, copy_database, prepare_output, run_mapping
from xdg_filter.errors import ImageError, MappingError, ScoresError
from xdg_filter.graph import connected_components, splits
from xdg_filter.report import Report
from xdg_filter.scorers.base import Scorer, ScoringInputs
from xdg_filter.scorers.file import check_tsv_safe, write_scores

DEFAULT_THRESHOLD = 0.8
DEFAULT_MIN_INLIERS = 15  # IncrementalPipelineOptions.min_num_matches


@dataclass
class FilterOptions:
    database: Path
    images: Path | None = None
    threshold: float = DEFAULT_THRESHOLD
    min_inliers: int = DEFAULT_MIN_INLIERS
    remove_mode: RemoveMode = RemoveMode.TOMBSTONE
    delete_matches: bool = False
    dry_run: bool = False
    scores_out: Path | None = None
    pairs_out: str | None = None
    graph_png: Path | None = None
    then_map: bool = False
    output: Path | None = None
    mapper: str = "incremental"
    compare: bool = False
    num_threads: int = -1
    seed: int = 0
    verbose: bool = False
    progress: bool = True  # tqdm bars on stderr (shown only on a terminal)
    lock_timeout: float = 5.0
    run_info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.database = Path(self.database)
        if self.images is not None:
            self.images = Path(self.images)
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if self.min_inliers < 1:
            raise ValueError(f"min_inliers must be >= 1, got {self.min_inliers}")
        self.remove_mode = RemoveMode(self.remove_mode)
        if self.delete_matches and self.remove_mode is not RemoveMode.DELETE:
            raise ValueError("--delete-matches needs --remove-mode delete")

    @property
    def map_output(self) -> Path:
        return self.output or self.database.parent / "sparse-xdg"


def decide(candidates: list[CandidatePair], p_match: dict[int, float], threshold: float):
    """A pair is removed iff p(match) < threshold; unscored pairs are kept untouched."""
    return [c for c in candidates if c.pair_id in p_match and p_match[c.pair_id] < threshold]


def check_image_folder(images: Path | None) -> None:
    if images is not None and not images.is_dir():
        raise ImageError(f"{images}: the image folder does not exist (--images)")


def run(
    options: FilterOptions,
    scorer: Scorer | Callable[[], Scorer],
    *,
    progress: Callable[[str], None] = lambda message: None,
) -> Report:
    """Score the candidates of ``options.database`` and neutralise those below the threshold.

    ``scorer`` may be a factory, so that an expensive model is only built once the database
    has been validated.
    """
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    check_image_folder(options.images)
    if options.then_map:
        prepare_output(options.map_output)
    db = ColmapDatabase.open(
        options.database, writable=not options.dry_run, lock_timeout=options.lock_timeout
    )
    try:
        listing = db.list_pairs(options.min_inliers)
        image_names = db.image_names()
        timings["list"] = time.perf_counter() - clock

        clock = time.perf_counter()
        if not isinstance(scorer, Scorer):
            scorer = scorer()
        progress(f"scoring {len(listing.candidates)} candidate pairs with {scorer.name}")
        scores = scorer.score(
            ScoringInputs(listing.candidates, options.database, options.images, image_names)
        )
        check_scores(listing.candidates, scores.p_match, scores.unscored)
        timings["score"] = time.perf_counter() - clock

        removed = decide(listing.candidates, scores.p_match, options.threshold)
        removed_ids = {p.pair_id for p in removed}
        edges = [(c.image_id1, c.image_id2) for c in listing.candidates]
        kept_edges = [
            (c.image_id1, c.image_id2) for c in listing.candidates if c.pair_id not in removed_ids
        ]
        before = connected_components(list(image_names), edges)
        after = connected_components(list(image_names), kept_edges)
        report = Report(
            database=options.database,
            scorer=scorer.name,
            threshold=options.threshold,
            min_inliers=options.min_inliers,
            dry_run=options.dry_run,
            remove_mode=options.remove_mode.value,
            delete_matches=options.delete_matches,
            listing=listing,
            p_match=scores.p_match,
            unscored=scores.unscored,
            removed=removed,
            image_names=image_names,
            components_before=before,
            components_after=after,
            timings=timings,
            scorer_note=getattr(scorer, "note", ""),
            scorer_details=getattr(scorer, "details", {}),
        )
        for _, pieces in splits(before, after):
            report.warnings.append(
                f"filtering splits a connected component of {sum(pieces)} images into "
                f"{' + '.join(map(str, pieces))}; the mapper will build separate models"
            )
        write_outputs(options, report)

        unfiltered_copy = None
        workdir = tempfile.TemporaryDirectory(prefix="xdg-filter-")
        if options.then_map and (options.compare or options.dry_run):
            unfiltered_copy = Path(workdir.name) / "unfiltered.db"
            copy_database(options.database, unfiltered_copy)

        clock = time.perf_counter()
        if not options.dry_run:
            report.edit = apply_edit(
                db,
                removed,
                scores.p_match,
                mode=options.remove_mode,
                delete_matches=options.delete_matches,
                run_info={
                    "scorer": scorer.name,
                    "threshold": options.threshold,
                    "min_inliers": options.min_inliers,
                    **options.run_info,
                },
            )
        timings["edit"] = time.perf_counter() - clock
    finally:
        db.close()

    with workdir:
        if options.then_map:
            try:
                map_database(options, report, unfiltered_copy, progress)
            except MappingError as err:
                # The edit has committed: report it (and how to undo it) along with the failure.
                report.mapping_error = str(err)
    return report


def map_database(options, report: Report, unfiltered_copy: Path | None, progress) -> None:
    """Map the filtered graph (and, with --compare, the unfiltered one) into the report."""
    clock = time.perf_counter()
    if options.dry_run:
        # Map what the edit would give, on a copy: a dry run never writes the user's file.
        filtered = unfiltered_copy.with_name("filtered.db")
        copy_database(unfiltered_copy, filtered)
        with ColmapDatabase.open(filtered, writable=True) as copy:
            apply_edit(
                copy,
                report.removed,
                report.p_match,
                mode=options.remove_mode,
                delete_matches=options.delete_matches,
            )
    else:
        filtered = options.database
    output = options.map_output
    common = dict(
        images_total=len(report.image_names),
        mapper=options.mapper,
        num_threads=options.num_threads,
        seed=options.seed,
        min_num_matches=options.min_inliers,
        verbose=options.verbose,
        progress=options.progress,
    )
    progress(f"mapping the filtered database ({options.mapper}) into {output}")
    report.mapping = run_mapping(filtered, options.images, output, **common)
    if options.compare:
        progress("mapping the unfiltered database for --compare")
        report.mapping_unfiltered = run_mapping(
            unfiltered_copy, options.images, output.with_name(output.name + "-unfiltered"), **common
        )
    report.timings["map"] = time.perf_counter() - clock


def check_scores(candidates, p_match: dict[int, float], unscored: dict[int, str]) -> None:
    """A scorer must score every candidate (or say why not), with p in [0, 1]."""
    ids = {c.pair_id for c in candidates}
    missing = ids - set(p_match) - set(unscored)
    if missing:
        raise ScoresError(f"the scorer returned no score for {len(missing)} candidate pair(s)")
    bad = [k for k, p in p_match.items() if not (0.0 <= p <= 1.0) or math.isnan(p)]
    if bad:
        raise ScoresError(f"the scorer returned p(match) outside [0, 1] for pair_id {bad[:5]}")


def write_outputs(options: FilterOptions, report: Report) -> None:
    if options.graph_png is not None:
        from xdg_filter.evaluate.plots import draw_match_graph

        removed = {p.pair_id for p in report.removed}
        edges = {True: [], False: []}
        for c in report.listing.candidates:
            edges[c.pair_id in removed].append((c.image_id1, c.image_id2))
        draw_match_graph(
            list(report.image_names),
            edges[False],
            edges[True],
            options.graph_png,
            names=report.image_names,
        )
        report.outputs["graph_png"] = str(options.graph_png)
    if options.scores_out is not None:
        write_scores(options.scores_out, report.listing.candidates, report.p_match)
        report.outputs["scores"] = str(options.scores_out)
    if options.pairs_out is not None:
        removed = {p.pair_id for p in report.removed}
        kept_path = Path(f"{options.pairs_out}.kept.txt")
        removed_path = Path(f"{options.pairs_out}.removed.txt")
        kept_lines, removed_lines, spaced = [], [], []
        for c in report.listing.candidates:
            check_tsv_safe(c.name1, c.name2)
            spaced += [n for n in (c.name1, c.name2) if " " in n]
            (removed_lines if c.pair_id in removed else kept_lines).append(f"{c.name1} {c.name2}")
        if spaced:
            report.warnings.append(
                f"{len(set(spaced))} image name(s) contain a space (e.g. {spaced[0]!r}): hloc "
                "and colmap matches_importer split pair lists on spaces"
            )
        kept_path.write_text("".join(line + "\n" for line in kept_lines), encoding="utf-8")
        removed_path.write_text("".join(line + "\n" for line in removed_lines), encoding="utf-8")
        report.outputs["pairs_kept"] = str(kept_path)
        report.outputs["pairs_removed"] = str(removed_path)


def score_read_only(options: FilterOptions, scorer: Scorer | Callable[[], Scorer]):
    """List and score the candidates without opening the database for writing.

    Returns (scorer, listing, image_names, scores). For --sweep, --shard and the torchrun
    ranks other than 0, which never edit.
    """
    check_image_folder(options.images)
    with ColmapDatabase.open(options.database, writable=False) as db:
        listing = db.list_pairs(options.min_inliers)
        image_names = db.image_names()
    if not isinstance(scorer, Scorer):
        scorer = scorer()
    scores = scorer.score(
        ScoringInputs(listing.candidates, options.database, options.images, image_names)
    )
    return scorer, listing, image_names, scores


def sweep(options: FilterOptions, scorer: Scorer | Callable[[], Scorer], taus=None):
    """For tau over a grid: how many pairs would go, and the components left. No edit."""
    from xdg_filter.evaluate.sweep import DEFAULT_TAUS, sweep_thresholds

    scorer, listing, image_names, scores = score_read_only(options, scorer)
    check_scores(listing.candidates, scores.p_match, scores.unscored)
    scored = [c for c in listing.candidates if c.pair_id in scores.p_match]
    unscored = [c for c in listing.candidates if c.pair_id not in scores.p_match]
    return scorer.name, sweep_thresholds(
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
    from xdg_filter.distributed import ShardScorer

    shard_scorer = ShardScorer(scorer, shard)
    _, listing, _, scores = score_read_only(options, shard_scorer)
    if scores.unscored:
        raise ScoresError(
            f"{len(scores.unscored)} pair(s) of this shard could not be scored "
            f"({next(iter(scores.unscored.values()))}); a shard file must be complete"
        )
    return write_scores(
        scores_out, listing.candidates, scores.p_match, comment=shard.header(listing.candidates)
    )


def undo(database: Path, *, force: bool = False, lock_timeout: float = 5.0):
    """Restore the pairs of the latest run on ``database``."""
    with ColmapDatabase.open(database, writable=True, lock_timeout=lock_timeout) as db:
        return undo_latest(db, force=force)


__all__ = [
    "FilterOptions",
    "run",
    "sweep",
    "score_shard",
    "score_read_only",
    "undo",
    "decide",
    "MappingResult",
]
