"""The steps of one filter run, each a function that returns its result:

    check outputs -> list candidates -> score -> decide -> write outputs -> edit -> map

:func:`xdg_filter.pipeline.run` chains them and builds the report from what they returned.
Every path a run will write is checked before anything is scored (:mod:`xdg_filter.outputs`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from xdg_filter.colmap.database import CandidatePair, ColmapDatabase, PairListing
from xdg_filter.colmap.edit import (
    EditResult,
    RemoveMode,
    apply_edit,
)
from xdg_filter.colmap.mapping import (
    MappingResult,
    copy_database,
    database_tables,
    refuse_foreign_models,
    run_mapping,
)
from xdg_filter.defaults import DEFAULT_LOCK_TIMEOUT, DEFAULT_MIN_INLIERS, DEFAULT_THRESHOLD
from xdg_filter.errors import ImageError, MappingError, ScoresError, UsageError
from xdg_filter.faults import pause_point
from xdg_filter.graph import Components, connected_components, split_warnings
from xdg_filter.outputs import (
    PICTURE_SUFFIXES,
    Output,
    check_models_hold_nothing,
    check_outputs,
    protected_files,
)
from xdg_filter.scorers.base import PairScores, Scorer, ScoringInputs
from xdg_filter.scorers.file import check_tsv_safe, format_scores

ScorerOrFactory = Scorer | Callable[[], Scorer]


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
    overwrite: bool = False  # --output may replace numbered model folders we did not write
    mapper: str = "incremental"
    compare: bool = False
    num_threads: int = -1
    seed: int = 0
    verbose: bool = False
    progress: bool = True  # tqdm bars on stderr (shown only on a terminal)
    lock_timeout: float = DEFAULT_LOCK_TIMEOUT
    run_info: dict = field(default_factory=dict)
    # Files the scorer reads (--scores) and the score store it writes: never outputs.
    reads: tuple[Path, ...] = ()
    score_store: Path | None = None
    report: Path | None = None  # the HTML report folder (REPORT/index.html)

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

    @property
    def unfiltered_output(self) -> Path:
        output = self.map_output
        return output.with_name(output.name + "-unfiltered")


# -- the steps -------------------------------------------------------------------------------


def planned_outputs(options: FilterOptions) -> list[Output]:
    """Every path this run will write."""
    outputs = []
    if options.scores_out is not None:
        outputs.append(Output("--scores-out", Path(options.scores_out)))
    if options.pairs_out is not None:
        for kind in ("kept", "removed"):
            outputs.append(Output("--pairs-out", Path(f"{options.pairs_out}.{kind}.txt")))
    if options.graph_png is not None:
        outputs.append(Output("--graph-png", Path(options.graph_png), suffixes=PICTURE_SUFFIXES))
    if options.score_store is not None:
        outputs.append(Output("--score-cache", Path(options.score_store), sqlite=True))
    if options.report is not None:
        outputs.append(Output("--report", Path(options.report), folder=True))
    if options.then_map:
        outputs.append(Output("--output", options.map_output, folder=True))
        if options.compare:
            outputs.append(Output("--output (unfiltered)", options.unfiltered_output, folder=True))
    return outputs


def check_run_outputs(options: FilterOptions) -> None:
    """Refuse (exit 2) before anything is scored any output that is unsafe or unwritable."""
    protected = protected_files(options.database, None, options.reads)
    planned = planned_outputs(options)
    check_outputs(planned, protected)
    if options.images is not None:
        # --scores-out or --graph-png naming a photo replaced it (exit 0, even with --dry-run).
        # The score store is exempt: beside a database kept among its photos, it is our own.
        photos = Path(options.images).resolve()
        for out in planned:
            real = Path(os.path.realpath(out.path))
            if out.folder or out.sqlite or not os.path.lexists(real):
                continue
            if photos in real.parents:
                raise UsageError(
                    f"{out.option} {out.path}: a file in the image folder {options.images}; an "
                    "output never replaces one, write it elsewhere"
                )
    if options.report is not None:
        from xdg_filter.html_report import report_dir_problem

        # The report replaces what it wrote before inside its folder: no other output and
        # nothing read may live there.
        files = [options.score_store, *options.reads]
        files += [out.path for out in planned if out.option != "--report"]
        problem = report_dir_problem(
            options.report, options.database, options.images, [p for p in files if p]
        )
        if problem:
            raise UsageError(problem)
    # The folders --then-map replaces numbered models in (check_outputs has checked them as
    # folders we may write); none may hold what the run protects, reads or writes besides.
    models = [out for out in planned if out.folder and out.option != "--report"]
    if models:
        guarded = dict(protected)
        if options.images is not None:
            guarded[os.path.realpath(options.images)] = "the image folder"
        for out in planned:
            if out not in models:
                guarded.setdefault(os.path.realpath(out.path), f"the {out.option} output")
        for out in models:
            check_models_hold_nothing(out.path, out.option, guarded)
            refuse_foreign_models(out.path, options.overwrite)


@dataclass(frozen=True)
class Listed:
    """What the database holds: the candidates and every image's name."""

    listing: PairListing
    image_names: dict[int, str]
    note: str = ""  # how a read-only open had to read the file


def list_candidates(options: FilterOptions) -> Listed:
    """Validate the database (writable unless a dry run) and list its candidate pairs."""
    check_image_folder(options.images)
    with ColmapDatabase.open(
        options.database, writable=not options.dry_run, lock_timeout=options.lock_timeout
    ) as db:
        listing = db.list_pairs(options.min_inliers)
        image_names = db.image_names()
        note = db.note
        if options.then_map:  # refused now, not after the edit when the mapper chokes on it
            db.check_mappable()
    check_image_names_inside(options.images, image_names)
    return Listed(listing, image_names, note)


@dataclass(frozen=True)
class Scored:
    scorer: str
    scores: PairScores
    note: str = ""
    details: dict = field(default_factory=dict)


def score(
    options: FilterOptions, scorer: ScorerOrFactory, listed: Listed, *, complete: bool = True
) -> Scored:
    """p(match) for every candidate (or the reason it could not be scored); ``complete=False``
    for a scorer that scores a slice (``--shard``, a torchrun rank)."""
    if not isinstance(scorer, Scorer):
        scorer = scorer()
    scores = scorer.score(
        ScoringInputs(
            listed.listing.candidates, options.database, options.images, listed.image_names
        )
    )
    if complete:
        check_scores(listed.listing.candidates, scores.p_match, scores.unscored)
    else:
        check_scores([], scores.p_match, {})
    return Scored(scorer.name, scores, getattr(scorer, "note", ""), getattr(scorer, "details", {}))


@dataclass(frozen=True)
class Decision:
    removed: list[CandidatePair]
    components_before: Components
    components_after: Components
    warnings: list[str]


def decide(listed: Listed, p_match: dict[int, float], threshold: float) -> Decision:
    """A pair is removed iff p(match) < threshold; unscored pairs are kept untouched."""
    candidates = listed.listing.candidates
    removed = removed_pairs(candidates, p_match, threshold)
    removed_ids = {p.pair_id for p in removed}
    nodes = list(listed.image_names)
    before = connected_components(nodes, [(c.image_id1, c.image_id2) for c in candidates])
    after = connected_components(
        nodes, [(c.image_id1, c.image_id2) for c in candidates if c.pair_id not in removed_ids]
    )
    return Decision(removed, before, after, split_warnings(before, after))


def removed_pairs(candidates: Sequence[CandidatePair], p_match: dict[int, float], threshold: float):
    return [c for c in candidates if c.pair_id in p_match and p_match[c.pair_id] < threshold]


def write_outputs(
    options: FilterOptions, listed: Listed, p_match: dict[int, float], decision: Decision
) -> tuple[dict[str, str], list[str]]:
    """Write --graph-png, --scores-out, --pairs-out (each atomically); returns what was
    written and any warnings."""
    from xdg_filter.outputs import write_atomic

    candidates = listed.listing.candidates
    removed = {p.pair_id for p in decision.removed}
    written: dict[str, str] = {}
    warnings: list[str] = []
    if options.graph_png is not None:
        import cv2

        from xdg_filter.evaluate.plots import draw_match_graph

        edges = {True: [], False: []}
        for c in candidates:
            edges[c.pair_id in removed].append((c.image_id1, c.image_id2))
        image = draw_match_graph(
            list(listed.image_names), edges[False], edges[True], None, names=listed.image_names
        )
        ok, encoded = cv2.imencode(Path(options.graph_png).suffix.lower(), image)
        if not ok:
            raise UsageError(f"--graph-png {options.graph_png}: cannot encode the picture")
        write_atomic(options.graph_png, encoded.tobytes(), option="--graph-png")
        written["graph_png"] = str(options.graph_png)
    if options.scores_out is not None:
        write_atomic(options.scores_out, format_scores(candidates, p_match), option="--scores-out")
        written["scores"] = str(options.scores_out)
    if options.pairs_out is not None:
        kept_lines, removed_lines, spaced = [], [], []
        for c in candidates:
            check_tsv_safe(c.name1, c.name2)
            spaced += [n for n in (c.name1, c.name2) if " " in n]
            (removed_lines if c.pair_id in removed else kept_lines).append(f"{c.name1} {c.name2}")
        if spaced:
            warnings.append(
                f"{len(set(spaced))} image name(s) contain a space (e.g. {spaced[0]!r}): hloc "
                "and colmap matches_importer split pair lists on spaces"
            )
        for kind, lines in (("kept", kept_lines), ("removed", removed_lines)):
            path = Path(f"{options.pairs_out}.{kind}.txt")
            write_atomic(path, "".join(line + "\n" for line in lines), option="--pairs-out")
            written[f"pairs_{kind}"] = str(path)
    return written, warnings


def edit_database(options: FilterOptions, scored: Scored, decision: Decision) -> EditResult | None:
    """The atomic edit with its undo record; None on a dry run or when nothing goes."""
    if options.dry_run or not decision.removed:
        return None
    with ColmapDatabase.open(
        options.database, writable=True, lock_timeout=options.lock_timeout
    ) as db:
        return apply_edit(
            db,
            decision.removed,
            scored.scores.p_match,
            mode=options.remove_mode,
            delete_matches=options.delete_matches,
            run_info={
                "scorer": scored.scorer,
                "threshold": options.threshold,
                "min_inliers": options.min_inliers,
                **options.run_info,
            },
        )


@dataclass(frozen=True)
class Mapped:
    mapping: MappingResult | None = None
    unfiltered: MappingResult | None = None
    error: str | None = None
    warnings: tuple[str, ...] = ()
    seconds: float = 0.0


def map_models(
    options: FilterOptions,
    decision: Decision,
    p_match: dict[int, float],
    unfiltered_copy: Path | None,
    images_total: int,
    progress: Callable[[str], None],
) -> Mapped:
    """Map the filtered graph (and, with --compare, the unfiltered one).

    A dry run maps a filtered copy, never the user's file. A mapper failure is returned, not
    raised: the edit has committed by now, and the report must say how to undo it.
    """
    clock = time.perf_counter()
    if options.dry_run:
        filtered = unfiltered_copy.with_name("filtered.db")
        copy_database(unfiltered_copy, filtered)
        with ColmapDatabase.open(filtered, writable=True) as copy:
            apply_edit(
                copy,
                decision.removed,
                p_match,
                mode=options.remove_mode,
                delete_matches=options.delete_matches,
            )
    else:
        filtered = options.database
    tables_before = database_tables(filtered)
    common = dict(
        images_total=images_total,
        mapper=options.mapper,
        num_threads=options.num_threads,
        seed=options.seed,
        min_num_matches=options.min_inliers,
        verbose=options.verbose,
        progress=options.progress,
        overwrite=options.overwrite,
    )
    mapping = unfiltered = error = None
    try:
        progress(f"mapping the filtered database ({options.mapper}) into {options.map_output}")
        pause_point("before-mapping")
        mapping = run_mapping(filtered, options.images, options.map_output, **common)
        if options.compare:
            progress("mapping the unfiltered database for --compare")
            unfiltered = run_mapping(
                unfiltered_copy, options.images, options.unfiltered_output, **common
            )
    except MappingError as err:
        error = str(err)
    warnings = []
    added = sorted(database_tables(filtered) - tables_before)
    if added and not options.dry_run:
        warnings.append(
            f"pycolmap added the COLMAP 4 table(s) {', '.join(added)} to {options.database} "
            "while mapping it (it upgrades COLMAP 3.x databases); COLMAP 3.x still reads the "
            "file, and --undo does not remove them"
        )
    return Mapped(mapping, unfiltered, error, tuple(warnings), time.perf_counter() - clock)


# -- checks shared by the steps --------------------------------------------------------------


def check_image_folder(images: Path | None) -> None:
    if images is None or images.is_dir():
        return
    if images.exists():  # a file, a pipe (a link to nothing does not exist)
        raise ImageError(f"{images}: not a folder (--images names the folder of the images)")
    raise ImageError(f"{images}: the image folder does not exist (--images)")


def check_image_names_inside(images: Path | None, image_names: dict[int, str]) -> None:
    """An image name is a path relative to --images; one that leaves it is refused."""
    if images is None:
        return
    for name in image_names.values():
        parts = Path(name).parts
        if Path(name).is_absolute() or ".." in parts:
            raise ImageError(
                f"image name {name!r} points outside the image folder {images}; COLMAP "
                "names are relative to --image_path. Refusing to read it"
            )


def check_scores(candidates, p_match: dict[int, float], unscored: dict[int, str]) -> None:
    """A scorer must score every candidate (or say why not), with p in [0, 1]."""
    ids = {c.pair_id for c in candidates}
    missing = ids - set(p_match) - set(unscored)
    if missing:
        raise ScoresError(f"the scorer returned no score for {len(missing)} candidate pair(s)")
    bad = [k for k, p in p_match.items() if not (0.0 <= p <= 1.0) or math.isnan(p)]
    if bad:
        raise ScoresError(f"the scorer returned p(match) outside [0, 1] for pair_id {bad[:5]}")
