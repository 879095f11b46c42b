"""``write_report(report, images, out_dir)``: the run's decisions as an offline HTML page.

``out_dir/index.html`` links only files inside ``out_dir`` by relative paths (pictures in
``pairs/``, ``thumbs/``, the graphs and models beside the page), loads nothing from the
network and runs no script: it opens from a file:// URL in any browser, and the folder can be
copied or zipped as a whole.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.colmap.edit import undo_log_path
from xdg_filter.colmap.mapping import MappingResult
from xdg_filter.evaluate.sweep import DEFAULT_TAUS, SweepRow, sweep_thresholds
from xdg_filter.html_report import page
from xdg_filter.html_report.pictures import (
    Thumbnails,
    draw_model_top_down,
    draw_pair,
    read_model,
    top_down_axes,
    write_jpeg,
)
from xdg_filter.html_report.sections import (
    footer,
    page_top,
    removed_intro,
    titles,
    write_removed_list,
)
from xdg_filter.html_report.sources import Keypoints, PreEditGeometries, camera_sizes
from xdg_filter.image_files import write_image
from xdg_filter.report import Report, fmt_sizes

MAX_PICTURED = 500  # removed pairs drawn; past it an even sample over p is drawn
PAGE_SIZE = 60  # pictured pairs per page
NEAR_TAU = 24  # kept pairs closest to tau, drawn
MARKER = ".xdg-filter-report"  # marks a folder this writer owns (it may be rewritten)


@dataclass
class Written:
    """What one call wrote, for the benchmark and the tests."""

    index: Path
    pictured: int = 0
    pages: int = 0
    thumbnails_made: int = 0
    thumbnails_reused: int = 0
    seconds: dict[str, float] = field(default_factory=dict)


def report_dir_problem(
    out_dir: Path,
    database: Path,
    images: Path | None = None,
    protected: Sequence[Path] = (),
    option: str = "--report",
) -> str | None:
    """Why ``out_dir`` must not receive a report, or None when it may.

    Refused: the database, its -wal / -shm / -journal, the undo log, the score store (and any
    path in ``protected``, e.g. a custom --score-cache) or a folder holding one of them; the
    image folder or a folder inside it (thumbnails would become images); an existing file; a
    non-empty folder that is not an earlier report. Call it before any work.
    """
    from xdg_filter.colmap.sqlite_files import side_files
    from xdg_filter.defaults import score_store_path

    out = Path(out_dir).resolve()
    database = Path(database)
    guarded = [
        *side_files(database),
        undo_log_path(database),
        score_store_path(database),
        *map(Path, protected),
    ]
    for path in guarded:
        target = path.resolve()
        if out == target or out in target.parents:
            return f"{option} {out_dir}: that is (or holds) {path}; choose a new folder"
    if images is not None:
        folder = Path(images).resolve()
        if out == folder or folder in out.parents:
            return (
                f"{option} {out_dir}: inside the image folder {images}; the thumbnails would "
                "become images of the scene. Choose a folder outside it"
            )
    if out.exists() and not out.is_dir():
        return f"{option} {out_dir}: exists and is not a folder"
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).exists():
        return (
            f"{option} {out_dir}: the folder is not empty and holds no earlier xdg-filter "
            "report; choose an empty or new folder"
        )
    return None


def write_report(
    report: Report,
    images: Path | None,
    out_dir: Path,
    *,
    sweep_rows: Sequence[SweepRow] | None = None,
    notes: Sequence[str] = (),
    max_pictured: int = MAX_PICTURED,
    page_size: int = PAGE_SIZE,
) -> Written:
    """Write ``out_dir/index.html`` and its pictures for ``report``; returns what it wrote.

    ``report``: a finished :class:`~xdg_filter.report.Report` (after the edit and mapping).
    The removed pairs' inliers are read from the undo log when the run edited the database,
    else from the database, read-only. ``sweep_rows``: a tau sweep already computed (else it
    is computed from ``report.p_match``). ``notes``: what the caller could not recover, shown
    at the top. Call :func:`report_dir_problem` before the run.
    """
    out_dir = Path(out_dir)
    clock = time.perf_counter()
    ours = ("pairs", "index.html", "report.json")
    if any((out_dir / name).exists() for name in ours) and not (out_dir / MARKER).exists():
        # A safety net behind report_dir_problem (which runs before the run, when the folder
        # may not exist yet; --then-map may have put models in it since): never clear pairs/
        # or overwrite an index.html that this writer did not write.
        raise FileExistsError(f"{out_dir}: not empty and not an earlier xdg-filter report")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MARKER).write_text("written by xdg-filter; safe to delete\n", encoding="utf-8")
    shutil.rmtree(out_dir / "pairs", ignore_errors=True)  # no stale picture survives
    (out_dir / "pairs").mkdir()
    written = Written(out_dir / "index.html")
    notes = list(notes)

    removed = sorted(report.removed, key=lambda c: (report.p_match[c.pair_id], c.pair_id))
    pictured = removed
    if len(removed) > max_pictured:
        pick = np.unique(np.linspace(0, len(removed) - 1, max_pictured).round().astype(int))
        pictured = [removed[k] for k in pick]
        notes.append(
            f"{len(removed)} pairs were removed: {len(pictured)} of them are drawn, evenly "
            f"spaced in p(match) from lowest to highest; all are in the list of removed pairs "
            f"and in report.json"
        )
    near = near_tau_pairs(report)
    geometries = PreEditGeometries(
        report.database,
        None if report.edit is None else report.edit.undo_log,
        None if report.edit is None else report.edit.run_id,
    )
    evidence: dict[int, str] = {}
    if report.scorer == "geometric":
        from xdg_filter.html_report.evidence import geometric_evidence

        evidence = geometric_evidence(geometries, report.listing.candidates)
        if not evidence and report.listing.candidates:
            notes.append(
                "the geometric scorer's evidence per pair is not shown: the graph is too big "
                "to read again for the report"
            )
    written.seconds["read"] = time.perf_counter() - clock

    clock = time.perf_counter()
    thumbs = Thumbnails(images, out_dir / "thumbs")
    cards = draw_pairs(report, [*pictured, *near], geometries, thumbs, out_dir, evidence)
    removed_cards, near_cards = cards[: len(pictured)], cards[len(pictured) :]
    written.pictured = len(cards)
    written.thumbnails_made, written.thumbnails_reused = thumbs.made, thumbs.reused
    written.seconds["pairs"] = time.perf_counter() - clock

    clock = time.perf_counter()
    graphs = draw_graphs(report, out_dir)
    models = draw_models(report, out_dir)
    written.seconds["graphs"] = time.perf_counter() - clock

    clock = time.perf_counter()
    if sweep_rows is None:
        sweep_rows = sweep_of_report(report)
    (out_dir / "report.json").write_text(json.dumps(report.to_json(), indent=2), encoding="utf-8")
    pages = [f"removed-{k + 1}.html" for k in range(max(1, -(-len(removed_cards) // page_size)))]
    pages[0] = "index.html"
    body = page_top(report, notes, graphs, models, sweep_rows, len(removed))
    first = removed_cards[:page_size]
    body += page.section(
        "removed",
        f"Removed pairs ({len(removed)}), lowest p(match) first",
        removed_intro(report, len(removed), len(removed_cards))
        + page.pager(pages, 0)
        + page.pair_cards(first, report.threshold)
        + page.pager(pages, 0),
    )
    body += page.section(
        "near",
        f"Kept pairs closest to \u03c4 ({len(near_cards)})",
        "<p>The kept pairs with the lowest p(match) \u2265 \u03c4: the decisions a slightly "
        "higher \u03c4 would change.</p>"
        + (page.pair_cards(near_cards, report.threshold) if near_cards else "<p>None.</p>"),
    )
    body += footer(report)
    title, subtitle = titles(report)
    toc = [
        ("#summary", "summary"),
        ("#graph", "match graph"),
        ("#scores", "p(match) and \u03c4"),
        *([("#models", "models")] if models else []),
        ("#removed", "removed pairs"),
        ("#near", "kept near \u03c4"),
        ("removed-list.html", "list of removed pairs"),
    ]
    written.index.write_text(page.document(title, subtitle, body, toc), encoding="utf-8")
    for k in range(1, len(pages)):
        chunk = removed_cards[k * page_size : (k + 1) * page_size]
        body = (
            '<p><a href="index.html">&larr; back to the summary</a></p>'
            + page.pager(pages, k)
            + page.pair_cards(chunk, report.threshold)
            + page.pager(pages, k)
        )
        sub = (
            f"{subtitle} \u2014 removed pairs {k * page_size + 1}\u2013{k * page_size + len(chunk)}"
        )
        (out_dir / pages[k]).write_text(page.document(title, sub, body), encoding="utf-8")
    for stale in out_dir.glob("removed-*.html"):
        if stale.name not in pages and stale.name != "removed-list.html":
            stale.unlink()
    write_removed_list(report, removed, out_dir / "removed-list.html")
    written.pages = len(pages)
    written.seconds["html"] = time.perf_counter() - clock
    return written


def near_tau_pairs(report: Report, count: int = NEAR_TAU) -> list[CandidatePair]:
    removed = {c.pair_id for c in report.removed}
    kept = [
        c
        for c in report.listing.candidates
        if c.pair_id not in removed and c.pair_id in report.p_match
    ]
    kept.sort(key=lambda c: (report.p_match[c.pair_id], c.pair_id))
    return kept[:count]


def draw_pairs(report, pairs, geometries, thumbs, out_dir, evidence) -> list[page.PairCard]:
    """Draw and write every pair picture; OpenCV releases the GIL, so threads share the work
    (SQLite reads stay on this thread)."""
    sizes = camera_sizes(report.database)
    matches = geometries.inlier_matches(c.pair_id for c in pairs)
    removed = {c.pair_id for c in report.removed}
    workers = min(8, os.cpu_count() or 2)

    def draw(c, keypoints1, keypoints2, inliers) -> page.PairCard:
        size1 = sizes.get(c.image_id1, (640, 480))
        size2 = sizes.get(c.image_id2, (640, 480))
        image1, image2 = thumbs.image(c.name1), thumbs.image(c.name2)
        picture = draw_pair(
            image1,
            image2,
            size1,
            size2,
            keypoints1,
            keypoints2,
            inliers,
        )
        name = f"pairs/{c.pair_id}.jpg"
        write_jpeg(out_dir / name, picture)
        problems = sorted({t.problem for t in (thumbs[c.name1], thumbs[c.name2]) if t.problem})
        if not len(inliers):
            problems.append("no stored inliers to draw")
        for image_name, image, (width, height) in (
            (c.name1, image1, size1),
            (c.name2, image2, size2),
        ):
            if image is not None and (image.shape[1] > image.shape[0]) != (width > height):
                problems.append(
                    f"{image_name} is {'portrait' if width < height else 'landscape'} in the "
                    "database's camera but not as a file (EXIF rotation?): its matches may be "
                    "misdrawn"
                )
        return page.PairCard(
            name,
            picture.shape[1],
            picture.shape[0],
            c.name1,
            c.name2,
            report.p_match.get(c.pair_id),
            c.pair_id in removed,
            c.num_inliers,
            c.pair_id,
            evidence.get(c.pair_id, ""),
            "; ".join(problems),
        )

    with ThreadPoolExecutor(workers) as pool, Keypoints(report.database) as keypoints:
        thumbs.prepare((n for c in pairs for n in (c.name1, c.name2)), pool)
        futures = [
            pool.submit(
                draw,
                c,
                keypoints[c.image_id1],
                keypoints[c.image_id2],
                matches.get(c.pair_id, np.zeros((0, 2), np.uint32)),
            )
            for c in pairs
        ]
        return [future.result() for future in futures]


def draw_graphs(report: Report, out_dir: Path) -> list[tuple[str, str, tuple[int, int]]]:
    from xdg_filter.evaluate.plots import draw_match_graph

    removed = {p.pair_id for p in report.removed}
    kept = [
        (c.image_id1, c.image_id2) for c in report.listing.candidates if c.pair_id not in removed
    ]
    cut = [(c.image_id1, c.image_id2) for c in report.listing.candidates if c.pair_id in removed]
    ids = sorted(report.image_names)
    if not ids:
        return []
    draw_match_graph(ids, kept, cut, out_dir / "graph-before.png", names=report.image_names)
    draw_match_graph(ids, kept, [], out_dir / "graph-after.png", names=report.image_names)
    verb = "would remove" if report.dry_run else "removed"
    graphs = [
        (
            "graph-before.png",
            f"Before: all {len(report.listing.candidates)} candidate pairs; red arcs: the "
            f"{len(cut)} the filter {verb}. Nodes are laid out from the kept pairs only, so a "
            "removed pair shows as an arc across the structure.",
            (1280, 960),
        ),
        (
            "graph-after.png",
            f"After: the {len(kept)} kept pairs; components {fmt_sizes(report.components_after)}.",
            (1280, 960),
        ),
    ]
    if report.mapping is not None and report.mapping.models:
        model = report.mapping.models[0]
        try:
            view = read_model(model.path, max_points=0)
        except Exception:  # an unreadable model is reported with the models
            return graphs
        ids_by_name = {name: i for i, name in report.image_names.items()}
        ground = view.centres @ top_down_axes(view).T
        positions = {
            ids_by_name[name]: (x, y)
            for name, (x, y) in zip(view.names, ground, strict=True)
            if name in ids_by_name
        }
        draw_match_graph(
            ids,
            kept,
            cut,
            out_dir / "graph-model.png",
            names=report.image_names,
            positions=positions,
            size=(1280, 720),  # a capture path from above is wider than it is deep
        )
        graphs.append(
            (
                "graph-model.png",
                f"The same pairs with each image at its camera centre in the filtered model "
                f"(largest model, {model.registered} images, seen from above); images not in "
                "it in the row below.",
                (1280, 720),
            )
        )
    return graphs


def draw_models(report: Report, out_dir: Path) -> list[tuple[str, MappingResult, list]]:
    """Per mapping (unfiltered first, then filtered): a top-down picture of each model."""
    order = {name: k for k, name in enumerate(sorted(report.image_names.values()))}
    shown = []
    for label, mapping in (("unfiltered", report.mapping_unfiltered), ("filtered", report.mapping)):
        if mapping is None:
            continue
        pictures = []
        for k, model in enumerate(mapping.models[:6]):
            name = f"model-{label}-{k}.png"
            try:
                view = read_model(model.path)
            except Exception as err:  # a model folder moved or unreadable: say so, go on
                pictures.append((None, f"model {k}: cannot read {model.path} ({err})"))
                continue
            title = f"{label} model {k}: {model.registered} images, {model.points} points"
            if not write_image(out_dir / name, draw_model_top_down(view, order, title=title)):
                pictures.append((None, f"model {k}: could not write {out_dir / name}"))
                continue
            pictures.append((name, f"{title} (from above; cameras coloured by file-name order)"))
        shown.append((label, mapping, pictures))
    return shown


def sweep_of_report(report: Report) -> list[SweepRow] | None:
    """The tau sweep of the run's scores (None when kept pairs' scores are not known): what
    ``--sweep`` prints, without scoring again."""
    scored = [c for c in report.listing.candidates if c.pair_id in report.p_match]
    missing = [c for c in report.listing.candidates if c.pair_id not in report.p_match]
    if any(c.pair_id not in report.unscored for c in missing):
        return None  # kept pairs whose scores were not recovered: a sweep would be wrong
    taus = sorted({*DEFAULT_TAUS, report.threshold})
    return sweep_thresholds(
        sorted(report.image_names),
        [(c.image_id1, c.image_id2) for c in scored],
        [report.p_match[c.pair_id] for c in scored],
        taus=taus,
        always_kept=[(c.image_id1, c.image_id2) for c in missing],
    )
