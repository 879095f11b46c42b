"""HTML for the report: plain markup, one inline style sheet, no script, no network.

Every function returns a string of HTML; every text that comes from the data (image names,
paths, messages) goes through :func:`esc`.
"""

from __future__ import annotations

import html
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

GENERATOR = "xdg-filter report"

STYLE = """
:root { --removed: #c0392b; --kept: #5b7083; --ink: #1d2329; --muted: #66717c;
        --rule: #dde2e7; --panel: #f6f8fa; }
* { box-sizing: border-box; }
body { margin: 0; font: 14px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, sans-serif;
       color: var(--ink); background: #fff; }
header { background: #22303c; color: #fff; padding: 18px 32px; }
header h1 { margin: 0; font-size: 21px; font-weight: 600; }
header p { margin: 4px 0 0; color: #c9d3dc; }
main { max-width: 1480px; margin: 0 auto; padding: 8px 32px 48px; }
nav.toc { margin: 14px 0 0; display: flex; flex-wrap: wrap; gap: 6px 18px; }
nav.toc a { color: #a9d1f5; }
h2 { font-size: 18px; margin: 34px 0 10px; padding-bottom: 4px;
     border-bottom: 1px solid var(--rule); }
h3 { font-size: 15px; margin: 18px 0 8px; }
a { color: #1f6fb2; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; margin: 16px 0 6px; }
.card { background: var(--panel); border: 1px solid var(--rule); border-radius: 6px;
        padding: 10px 16px; min-width: 150px; }
.card .value { font-size: 24px; font-weight: 600; }
.card .label { color: var(--muted); font-size: 12.5px; }
.card.removed .value { color: var(--removed); }
.note { background: #fff8e5; border: 1px solid #f0d58c; border-radius: 6px;
        padding: 8px 14px; margin: 10px 0; }
.note.warn { background: #fdecea; border-color: #f5b7b1; }
.note ul { margin: 4px 0; padding-left: 20px; }
table { border-collapse: collapse; margin: 6px 0; }
td, th { padding: 3px 10px; border-bottom: 1px solid var(--rule); text-align: left;
         vertical-align: top; }
th { background: var(--panel); font-weight: 600; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.current td { background: #fff3c4; font-weight: 600; }
table.facts th { background: none; color: var(--muted); font-weight: normal; white-space: nowrap; }
code, .mono { font-family: ui-monospace, "SFMono-Regular", Menlo, Consolas, monospace;
              font-size: 12.5px; }
.figures { display: flex; flex-wrap: wrap; gap: 18px; align-items: flex-start; }
figure { margin: 0; }
figure img { display: block; max-width: 100%; height: auto; border: 1px solid var(--rule); }
figcaption { color: var(--muted); font-size: 12.5px; margin-top: 4px; max-width: 720px; }
.graph { flex: 0 1 calc(50% - 9px); min-width: 0; }
.graph img { width: 100%; }
.col { flex: 1 1 560px; max-width: 680px; min-width: 0; }
.col td { word-break: break-all; }
.col svg { max-width: 100%; height: auto; }
.pairs { display: grid; grid-template-columns: repeat(auto-fill, minmax(400px, 1fr)); gap: 18px; }
.pair { border: 1px solid var(--rule); border-radius: 6px; overflow: hidden; background: #fff; }
.pair img { display: block; width: 100%; height: auto; border: 0; }
.pair .meta { padding: 6px 10px 8px; }
.pair .names { font-weight: 600; word-break: break-all; }
.pair .nums { color: var(--muted); font-size: 12.5px; }
.pair .evidence { font-size: 12.5px; margin-top: 3px; }
.p { font-weight: 600; }
.p.removed { color: var(--removed); }
.p.kept { color: var(--kept); }
.pager { margin: 14px 0; display: flex; flex-wrap: wrap; gap: 6px; }
.pager a, .pager span { padding: 2px 9px; border: 1px solid var(--rule); border-radius: 4px;
                        text-decoration: none; }
.pager span { background: #22303c; color: #fff; }
details { margin: 8px 0; }
summary { cursor: pointer; color: #1f6fb2; }
pre { background: var(--panel); padding: 10px; overflow: auto; max-height: 420px; font-size: 12px; }
footer { color: var(--muted); font-size: 12.5px; margin-top: 40px;
         border-top: 1px solid var(--rule); padding-top: 10px; }
"""


def esc(value: object) -> str:
    return html.escape(str(value), quote=True)


def document(title: str, subtitle: str, body: str, toc: Sequence[tuple[str, str]] = ()) -> str:
    links = "".join(f'<a href="{esc(href)}">{esc(text)}</a>' for href, text in toc)
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f'<meta name="generator" content="{GENERATOR}">'
        f"<title>{esc(title)}</title><style>{STYLE}</style></head><body>"
        f"<header><h1>{esc(title)}</h1><p>{esc(subtitle)}</p>"
        + (f'<nav class="toc">{links}</nav>' if links else "")
        + f"</header><main>{body}</main></body></html>\n"
    )


def section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>{body}</section>'


def cards(items: Iterable[tuple[str, str, str]]) -> str:
    """(value, label, extra css class) boxes."""
    return (
        '<div class="cards">'
        + "".join(
            f'<div class="card {esc(kind)}"><div class="value">{esc(value)}</div>'
            f'<div class="label">{esc(label)}</div></div>'
            for value, label, kind in items
        )
        + "</div>"
    )


def note(lines: Sequence[str], title: str, warn: bool = False) -> str:
    if not lines:
        return ""
    items = "".join(f"<li>{esc(line)}</li>" for line in lines)
    return f'<div class="note{" warn" if warn else ""}"><b>{esc(title)}</b><ul>{items}</ul></div>'


def facts(rows: Iterable[tuple[str, str]]) -> str:
    body = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v)}</td></tr>" for k, v in rows)
    return f'<table class="facts">{body}</table>'


def table(
    header: Sequence[str],
    rows: Iterable[Sequence[object]],
    numeric: Sequence[bool] = (),
    current: Iterable[bool] | None = None,
) -> str:
    numeric = list(numeric) + [False] * (len(header) - len(numeric))
    head = "".join(
        f'<th class="{"num" if n else ""}">{esc(h)}</th>'
        for h, n in zip(header, numeric, strict=True)
    )
    current = iter(current) if current is not None else None
    body = []
    for row in rows:
        mark = ' class="current"' if current is not None and next(current) else ""
        cells = "".join(
            f'<td class="{"num" if n else ""}">{esc(v)}</td>'
            for v, n in zip(row, numeric, strict=True)
        )
        body.append(f"<tr{mark}>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def figure(
    src: str, caption: str, css: str = "", width: int | None = None, height: int | None = None
) -> str:
    size = f' width="{width}" height="{height}"' if width and height else ""
    return (
        f'<figure class="{esc(css)}"><a href="{esc(src)}">'
        f'<img src="{esc(src)}" alt="{esc(caption)}"{size}></a>'
        f"<figcaption>{esc(caption)}</figcaption></figure>"
    )


@dataclass(frozen=True)
class PairCard:
    picture: str | None  # relative path
    width: int
    height: int
    name1: str
    name2: str
    p_match: float | None
    removed: bool
    inliers: int
    pair_id: int
    evidence: str = ""
    problem: str = ""


def pair_cards(pairs: Sequence[PairCard], threshold: float) -> str:
    out = []
    for c in pairs:
        p = "not recovered" if c.p_match is None else f"{c.p_match:.3f}"
        verdict = "removed" if c.removed else "kept"
        picture = (
            f'<img src="{esc(c.picture)}" alt="{esc(c.name1)} and {esc(c.name2)}" '
            f'width="{c.width}" height="{c.height}">'
            if c.picture
            else ""
        )
        out.append(
            f'<div class="pair">{picture}<div class="meta">'
            f'<div class="names">{esc(c.name1)} &harr; {esc(c.name2)}</div>'
            f'<div class="nums"><span class="p {verdict}">p(match) {esc(p)}</span> '
            f"({verdict}: p {'&lt;' if c.removed else '&ge;'} &tau; = {threshold:g}) &middot; "
            f"{c.inliers} inliers &middot; pair_id <span class=mono>{c.pair_id}</span></div>"
            + (f'<div class="evidence">{esc(c.evidence)}</div>' if c.evidence else "")
            + (f'<div class="nums">{esc(c.problem)}</div>' if c.problem else "")
            + "</div></div>"
        )
    return f'<div class="pairs">{"".join(out)}</div>'


def pager(pages: Sequence[str], current: int) -> str:
    if len(pages) <= 1:
        return ""
    links = []
    for k, href in enumerate(pages):
        label = f"{k + 1}"
        links.append(
            f"<span>{label}</span>" if k == current else f'<a href="{esc(href)}">{label}</a>'
        )
    return f'<div class="pager">pages of removed pairs: {"".join(links)}</div>'


def histogram_svg(
    edges: Sequence[float],
    removed: Sequence[int],
    kept: Sequence[int],
    threshold: float,
    width: int = 640,
    height: int = 300,
) -> str:
    """Stacked bars of p(match) per bin (removed red, kept grey-blue), tau dashed."""
    left, right, top, bottom = 56, 16, 26, 44
    plot_w, plot_h = width - left - right, height - top - bottom
    totals = [r + k for r, k in zip(removed, kept, strict=True)]
    peak = max(max(totals, default=0), 1)
    step = _nice_step(peak)
    y_max = step * -(-peak // step)

    def x(v: float) -> float:
        return left + v * plot_w

    def y(count: float) -> float:
        return top + plot_h - count / y_max * plot_h

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
        f'viewBox="0 0 {width} {height}" role="img" aria-label="histogram of p(match)">',
        "<style>text{font:12px system-ui,sans-serif;fill:#444}</style>",
    ]
    tick = 0
    while tick <= y_max:
        parts.append(
            f'<line x1="{left}" x2="{left + plot_w}" y1="{y(tick):.1f}" y2="{y(tick):.1f}" '
            'stroke="#e6e9ec"/>'
            f'<text x="{left - 6}" y="{y(tick) + 4:.1f}" text-anchor="end">{tick}</text>'
        )
        tick += step
    for k in range(len(edges) - 1):
        x0, x1 = x(edges[k]) + 1, x(edges[k + 1]) - 1
        base = 0
        for count, colour, what in (
            (removed[k], "#c0392b", "removed"),
            (kept[k], "#7f93a6", "kept"),
        ):
            if count:
                parts.append(
                    f'<rect x="{x0:.1f}" y="{y(base + count):.1f}" width="{x1 - x0:.1f}" '
                    f'height="{y(base) - y(base + count):.1f}" fill="{colour}">'
                    f"<title>p in [{edges[k]:.2f}, {edges[k + 1]:.2f}): {count} {what}</title>"
                    "</rect>"
                )
                base += count
    for v in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0):
        parts.append(
            f'<text x="{x(v):.1f}" y="{top + plot_h + 16}" text-anchor="middle">{v:.1f}</text>'
        )
    parts.append(
        f'<line x1="{left}" x2="{left + plot_w}" y1="{top + plot_h}" y2="{top + plot_h}" '
        'stroke="#444"/>'
        f'<line x1="{x(threshold):.1f}" x2="{x(threshold):.1f}" y1="{top - 6}" y2="{top + plot_h}" '
        'stroke="#111" stroke-width="1.5" stroke-dasharray="5,4"/>'
        f'<text x="{x(threshold) - 4:.1f}" y="{top - 10}" text-anchor="end">'
        f"&#964; = {threshold:g}: "
        "p &lt; &#964; removed</text>"
        f'<text x="{left + plot_w / 2}" y="{height - 8}" text-anchor="middle">p(match)</text>'
        f'<text x="{left}" y="{top - 10}" text-anchor="start">pairs</text>'
        "</svg>"
    )
    return "".join(parts)


def _nice_step(peak: int) -> int:
    raw = max(peak / 5, 1)
    power = 10 ** len(str(int(raw))) // 10
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
