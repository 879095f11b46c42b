"""The sections of the report page, as HTML strings, from a finished report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from xdg_filter.colmap.database import CandidatePair
from xdg_filter.html_report import page
from xdg_filter.report import Report, fmt_mapping, fmt_sizes

MAX_LISTED = 20000  # rows of the plain list of removed pairs (report.json has them all)


def titles(report: Report) -> tuple[str, str]:
    verb = "would remove" if report.dry_run else "removed"
    title = f"xdg-filter: {report.database.name}"
    subtitle = (
        f"{report.database} \u2014 scorer {report.scorer}, \u03c4 = {report.threshold:g}: "
        f"{verb} {len(report.removed)} of {len(report.listing.candidates)} candidate pairs"
        + (" (dry run: the database is unchanged)" if report.dry_run else "")
    )
    return title, subtitle


def page_top(report, notes, graphs, models, sweep_rows, num_removed) -> str:
    n = len(report.listing.candidates)
    verb = "would remove" if report.dry_run else "removed"
    boxes = [
        (str(len(report.image_names)), "images", ""),
        (str(n), f"candidate pairs (\u2265 {report.min_inliers} inliers)", ""),
        (str(num_removed), f"{verb} (p < {report.threshold:g})", "removed"),
        (str(report.kept), "kept", ""),
        (fmt_sizes(report.components_before), "components before", ""),
        (fmt_sizes(report.components_after), "components after", ""),
    ]
    if report.mapping is not None:
        boxes.append((report.mapping.registered_text, "registered per model (filtered)", ""))
    if report.mapping_unfiltered is not None:
        boxes.append((report.mapping_unfiltered.registered_text, "registered (unfiltered)", ""))
    body = page.cards(boxes)
    body += page.note(notes, "Read this first")
    body += page.note(report.warnings, "Warnings", warn=True)
    unscored = report.to_json()["unscored"]
    body += page.note(
        [
            f"{u['image1']}  {u['image2']}  (pair_id {u['pair_id']}): {u['reason']}"
            for u in unscored[:50]
        ]
        + ([f"... {len(unscored) - 50} more in report.json"] if len(unscored) > 50 else []),
        f"{len(unscored)} candidate pair(s) could not be scored and were kept untouched",
    )
    if report.mapping_error:
        body += page.note([report.mapping_error], "The mapper failed", warn=True)
    body += page.section("summary", "Run summary", page.facts(summary_rows(report)))
    body += page.section(
        "graph",
        "Match graph",
        '<div class="figures">'
        + "".join(page.figure(src, text, "graph", *size) for src, text, size in graphs)
        + "</div>",
    )
    body += page.section("scores", "p(match) and \u03c4", scores_block(report, sweep_rows))
    if models:
        body += page.section("models", "Models", models_block(models))
    return body


def summary_rows(report: Report) -> list[tuple[str, str]]:
    facts = report.to_json()
    pairs = facts["pairs"]
    rows = [
        ("database", str(report.database)),
        ("scorer", report.scorer + (f" \u2014 {report.scorer_note}" if report.scorer_note else "")),
        ("threshold \u03c4", f"{report.threshold:g} (a pair is removed iff p(match) < \u03c4)"),
        ("candidates", f"{pairs['candidates']} pairs with \u2265 {report.min_inliers} inliers"),
        ("scored / kept / removed", f"{pairs['scored']} / {pairs['kept']} / {pairs['removed']}"),
        (
            "left untouched",
            f"{pairs['below_min_inliers']} below --min-inliers, "
            f"{pairs['unverified']} unverified, {pairs['unscored']} unscored",
        ),
        (
            "components",
            f"before {fmt_sizes(report.components_before)}, after "
            f"{fmt_sizes(report.components_after)}",
        ),
    ]
    if report.edit is not None:
        rows.append(
            (
                "edit",
                f"{report.remove_mode}"
                + (" (matches deleted too)" if report.delete_matches else "")
                + f", run {report.edit.run_id} in {report.edit.undo_log}; undo: "
                f"xdg-filter '{report.database}' --undo",
            )
        )
    else:
        rows.append(
            ("edit", "none (--dry-run): the database is unchanged" if report.dry_run else "none")
        )
    for label, mapping in (("unfiltered", report.mapping_unfiltered), ("mapping", report.mapping)):
        if mapping is not None:
            rows.append((label, fmt_mapping(mapping)))
    if facts["scorer_details"]:
        rows.append(("scorer details", json.dumps(facts["scorer_details"])))
    for key, path in report.outputs.items():
        rows.append((f"wrote {key}", path))
    if report.timings:
        rows.append(("timings", ", ".join(f"{k} {v:.2f} s" for k, v in report.timings.items())))
    rows.append(("JSON", "report.json beside this page: the --json report of this run"))
    return rows


def scores_block(report: Report, sweep_rows) -> str:
    values = np.array(list(report.p_match.values()), np.float64)
    removed_ids = {c.pair_id for c in report.removed}
    is_removed = np.array([k in removed_ids for k in report.p_match], bool)
    edges = np.linspace(0, 1, 21)
    removed_counts, _ = np.histogram(values[is_removed], edges)
    kept_counts, _ = np.histogram(values[~is_removed], edges)
    text = (
        f"<p>{len(values)} scored pairs"
        + (
            f" ({len(report.listing.candidates) - len(values)} without a score)"
            if len(values) < len(report.listing.candidates)
            else ""
        )
        + ". Bars stack the removed (red) and kept (grey) pairs of each bin of width 0.05.</p>"
    )
    svg = page.histogram_svg(
        edges.tolist(), removed_counts.tolist(), kept_counts.tolist(), report.threshold
    )
    if sweep_rows is None:
        sweep = "<p>No \u03c4 sweep: the p(match) of the kept pairs is not known.</p>"
    else:
        sweep = (
            "<h3>\u03c4 sweep</h3><p>What each \u03c4 would remove, and the components of the "
            "graph of kept pairs (no mapping).</p>"
            + page.table(
                ["\u03c4", "removed", "kept", "components", "largest components"],
                [
                    (
                        f"{r.tau:g}",
                        r.removed,
                        r.kept,
                        r.num_components,
                        ", ".join(map(str, r.component_sizes[:6]))
                        + (", \u2026" if r.num_components > 6 else ""),
                    )
                    for r in sweep_rows
                ],
                numeric=[True, True, True, True, False],
                current=[abs(r.tau - report.threshold) < 1e-9 for r in sweep_rows],
            )
        )
    return f'<div class="figures"><div class="col">{text}{svg}</div><div>{sweep}</div></div>'


def models_block(models) -> str:
    out = ['<div class="figures">']
    for label, mapping, pictures in models:
        rows = [
            (k, m.registered, m.points, f"{m.mean_reprojection_error:.3f}", str(m.path))
            for k, m in enumerate(mapping.models)
        ]
        out.append(
            f'<div class="col"><h3>{page.esc(label)} ({page.esc(mapping.mapper)}): '
            f"{mapping.registered_total} of {mapping.images_total} images registered</h3>"
            + page.table(
                ["model", "registered", "points", "MRE px", "path"],
                rows,
                numeric=[True, True, True, True, False],
            )
            + "".join(
                page.figure(src, text, width=640, height=480) if src else f"<p>{page.esc(text)}</p>"
                for src, text in pictures
            )
            + "</div>"
        )
    out.append("</div>")
    return "".join(out)


def removed_intro(report: Report, total: int, pictured: int) -> str:
    return (
        "<p>Each pair shows its two images side by side with its verified inlier matches "
        f"(up to 150 drawn), coloured by position in the first image. {pictured} of {total} "
        'drawn; the <a href="removed-list.html">list of removed pairs</a> names them all.</p>'
    )


def write_removed_list(report: Report, removed: list[CandidatePair], path: Path) -> None:
    rows = [
        (k + 1, c.name1, c.name2, f"{report.p_match[c.pair_id]:.4f}", c.num_inliers, c.pair_id)
        for k, c in enumerate(removed[:MAX_LISTED])
    ]
    more = (
        f"<p>The first {MAX_LISTED} of {len(removed)}; report.json lists them all.</p>"
        if len(removed) > MAX_LISTED
        else ""
    )
    body = (
        '<p><a href="index.html">&larr; back to the summary</a></p>'
        + more
        + page.table(
            ["#", "image1", "image2", "p(match)", "inliers", "pair_id"],
            rows,
            numeric=[True, False, False, True, True, True],
        )
    )
    title, subtitle = titles(report)
    path.write_text(
        page.document(title, f"{subtitle} \u2014 every removed pair", body), encoding="utf-8"
    )


def footer(report: Report) -> str:
    return (
        "<footer>Written by xdg-filter from the run's report"
        + (
            f"; the removed pairs' inliers come from the undo log {page.esc(report.edit.undo_log)}"
            if report.edit is not None
            else ""
        )
        + ". Everything on this page is in this folder; it loads nothing from the network."
        + "</footer>"
    )
