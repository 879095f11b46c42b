"""Scores computed elsewhere, read from the TSV that ``--scores-out`` writes.

The exchange format, one scored pair a line, keyed by image *names* (never by row position):

    image1<TAB>image2<TAB>p_match<TAB>inliers<TAB>pair_id

The header line is written and, when present, read by column name; ``inliers`` and ``pair_id``
are optional on input (when ``pair_id`` is given it must agree with the database, which catches
a file written for another database). Lines starting with ``#`` before the header are comments
(after it, a line is a pair even when an image name starts with ``#``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from xdg_filter.colmap.database import CandidatePair, image_pair_to_pair_id
from xdg_filter.errors import ScoresError, clip
from xdg_filter.scorers.base import PairScores, ScoringInputs

COLUMNS = ("image1", "image2", "p_match", "inliers", "pair_id")


@dataclass(frozen=True)
class ScoreLine:
    image1: str
    image2: str
    p_match: float
    pair_id: int | None
    where: str  # "file:line", for messages


def format_scores(
    candidates: Sequence[CandidatePair], p_match: dict[int, float], comment: str | None = None
) -> str:
    """Every scored candidate as TSV lines (after a ``# comment`` line, if given)."""
    lines = ([comment] if comment else []) + ["\t".join(COLUMNS)]
    for pair in candidates:
        if pair.pair_id in p_match:
            check_tsv_safe(pair.name1, pair.name2)
            lines.append(
                f"{pair.name1}\t{pair.name2}\t{p_match[pair.pair_id]:.6f}\t"
                f"{pair.num_inliers}\t{pair.pair_id}"
            )
    return "\n".join(lines) + "\n"


def check_tsv_safe(*names: str) -> None:
    for name in names:
        if "\t" in name or "\n" in name or "\r" in name:
            raise ScoresError(
                f"image name {name!r} contains a tab, newline or carriage return; cannot write TSV"
            )


def read_score_text(path: Path) -> str:
    """The whole score file as text, read once (so ``--scores <(cmd)``, a pipe, works).

    UTF-8 (with or without a BOM) and UTF-16 with a BOM (what spreadsheet exports write) are
    read; anything else, a folder, a device or a socket is a :class:`ScoresError`.
    """
    import stat

    try:
        mode = Path(path).stat().st_mode
        if stat.S_ISDIR(mode):
            raise ScoresError(f"{path}: is a folder, not a score file")
        if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
            raise ScoresError(f"{path}: not a regular file or pipe (a device or socket)")
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise ScoresError(f"{path}: no such score file") from None
    except OSError as err:
        raise ScoresError(f"{path}: cannot read the score file ({err.strerror or err})") from None
    encoding = "utf-16" if data[:2] in (b"\xff\xfe", b"\xfe\xff") else "utf-8-sig"
    try:
        text = data.decode(encoding)
    except UnicodeDecodeError as err:
        raise ScoresError(
            f"{path}: not a text score file (byte {err.start} is not valid {encoding}; "
            "expected UTF-8 TSV lines: image1, image2, p_match)"
        ) from None
    if "\0" in text:
        raise ScoresError(f"{path}: not a text score file (it contains NUL bytes)")
    return text


def read_score_lines(path: Path, text: str | None = None) -> list[ScoreLine]:
    """Parse a score file (``text``: its content, when it was already read)."""
    if text is None:
        text = read_score_text(path)
    columns: dict[str, int] | None = None
    lines = []
    # Lines end at a newline only (a CRLF's CR is dropped; a file of bare CRs is split on
    # them): str.splitlines would also split inside an image name holding \x0b, \x1c or
    # U+2028, which COLMAP allows.
    rows = text.split("\n") if "\n" in text or "\r" not in text else text.split("\r")
    for number, raw in enumerate(rows, start=1):
        raw = raw.removesuffix("\r")
        # Comments come before the header (as --scores-out writes them); after it, a line is
        # a pair even when its first image name starts with '#'.
        if not raw.strip() or (raw.startswith("#") and columns is None):
            continue
        fields = raw.split("\t")
        where = f"{path}:{number}"
        names = [field.strip() for field in fields]  # "p_match " is the header too
        if columns is None and "p_match" in names:
            repeated = sorted({name for name in names if names.count(name) > 1 and name})
            if repeated:
                raise ScoresError(
                    f"{where}: header names column(s) {', '.join(repeated)} more than once"
                )
            columns = {name: k for k, name in enumerate(names)}
            missing = {"image1", "image2", "p_match"} - set(columns)
            if missing:
                raise ScoresError(f"{where}: header lacks column(s) {', '.join(sorted(missing))}")
            continue
        index = columns or {"image1": 0, "image2": 1, "p_match": 2}
        if len(fields) <= max(index[c] for c in ("image1", "image2", "p_match")):
            raise ScoresError(
                f"{where}: expected tab-separated image1, image2, p_match; got {raw!r}"
            )
        try:
            p = float(fields[index["p_match"]])
        except ValueError:
            raise ScoresError(
                f"{where}: p_match {fields[index['p_match']]!r} is not a number"
            ) from None
        if not (0.0 <= p <= 1.0) or math.isnan(p):
            raise ScoresError(f"{where}: p_match {p} is outside [0, 1]")
        pair_id = None
        if "pair_id" in index and index["pair_id"] < len(fields) and fields[index["pair_id"]]:
            try:
                pair_id = int(fields[index["pair_id"]])
            except ValueError:
                raise ScoresError(
                    f"{where}: pair_id {fields[index['pair_id']]!r} is not an int"
                ) from None
        lines.append(ScoreLine(fields[index["image1"]], fields[index["image2"]], p, pair_id, where))
    return lines


def match_scores_to_pairs(
    lines: Iterable[ScoreLine], image_names: dict[int, str]
) -> dict[int, float]:
    """Key score lines by the database's pair_id; unknown names or conflicts are an error."""
    image_ids = {name: image_id for image_id, name in image_names.items()}
    unknown = sorted({n for line in lines for n in (line.image1, line.image2)} - set(image_ids))
    if unknown:
        raise ScoresError(
            f"{len(unknown)} image name(s) in the score file are not in the database: "
            f"{shorten(unknown)}. Was the file written for another database?"
        )
    p_match: dict[int, float] = {}
    seen_at: dict[int, str] = {}
    for line in lines:
        pair_id = image_pair_to_pair_id(image_ids[line.image1], image_ids[line.image2])
        if line.pair_id is not None and line.pair_id != pair_id:
            raise ScoresError(
                f"{line.where}: pair_id {line.pair_id} for {line.image1} / {line.image2}, but "
                f"this database gives that pair pair_id {pair_id}: the file was written for "
                "another database"
            )
        if pair_id in p_match and p_match[pair_id] != line.p_match:
            raise ScoresError(
                f"{line.where}: {line.image1} / {line.image2} scored {line.p_match} here but "
                f"{p_match[pair_id]} at {seen_at[pair_id]}"
            )
        p_match[pair_id], seen_at[pair_id] = line.p_match, line.where
    return p_match


def shorten(items: Sequence[str], limit: int = 10, width: int = 80) -> str:
    """The first ``limit`` items, each cut to ``width`` characters (a 5 MB "name" in a damaged
    file was echoed whole into the error message)."""
    cut = [clip(i, width) for i in items]
    shown = ", ".join(cut[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def read_shard_header(path: Path, text: str) -> tuple[int, int, int, str] | None:
    """(K, N, candidates, fingerprint) of a file written by ``--shard K/N``, else None."""
    from xdg_filter.scorers.shard import SHARD_HEADER

    first = text.split("\n", 1)[0].strip()
    if not first.startswith(SHARD_HEADER):
        return None
    try:
        fields = first[len(SHARD_HEADER) :].split()
        k, n = (int(x) for x in fields[0].split("/"))
        values = dict(f.split("=", 1) for f in fields[1:])
        return k, n, int(values["candidates"]), values["fingerprint"]
    except (ValueError, KeyError, IndexError):
        raise ScoresError(f"{path}:1: malformed shard header {first!r}") from None


def check_shards(
    paths: Sequence[Path], texts: Sequence[str], candidates: Sequence[CandidatePair]
) -> None:
    """Shard files must be exactly 1..N of one split of these very candidates."""
    from xdg_filter.scorers.shard import candidates_fingerprint

    # A path given twice counts twice.
    headers = [
        (path, read_shard_header(path, text)) for path, text in zip(paths, texts, strict=True)
    ]
    shards = [(p, h) for p, h in headers if h is not None]
    if not shards:
        return
    plain = [str(p) for p, h in headers if h is None]
    if plain:
        raise ScoresError(f"mixing shard files with plain score files ({', '.join(plain)})")
    counts = {h[1] for _, h in shards}
    if len(counts) > 1:
        raise ScoresError(f"shard files of different splits (N = {sorted(counts)})")
    (count,) = counts
    fingerprint = candidates_fingerprint(candidates)
    stale = [str(p) for p, h in shards if h[3] != fingerprint]
    if stale:
        raise ScoresError(
            f"shard file(s) {', '.join(stale)} were scored for another candidate set (the "
            "database changed, or another --min-inliers); score them again"
        )
    seen: dict[int, list[str]] = {}
    for path, h in shards:
        seen.setdefault(h[0], []).append(str(path))
    overlapping = {k: v for k, v in seen.items() if len(v) > 1}
    if overlapping:
        shown = "; ".join(f"shard {k}/{count} in {', '.join(v)}" for k, v in overlapping.items())
        raise ScoresError(f"overlapping shards: {shown}")
    missing = sorted(set(range(1, count + 1)) - set(seen))
    if missing:
        raise ScoresError(
            f"missing shard(s) {', '.join(f'{k}/{count}' for k in missing)}: "
            f"{len(missing)} of {count} slices were not given"
        )


class FileScorer:
    """Applies scores from one or more TSV files; every candidate must have a score."""

    name = "file"
    per_pair = True

    def __init__(self, paths: Sequence[Path], note: str = ""):
        if not paths:
            raise ScoresError("--scorer file needs at least one --scores FILE")
        self.paths = [Path(p) for p in paths]
        self.note = note or ", ".join(map(str, self.paths))

    def score(self, inputs: ScoringInputs) -> PairScores:
        texts = [read_score_text(path) for path in self.paths]
        check_shards(self.paths, texts, inputs.candidates)
        lines = [
            line
            for path, text in zip(self.paths, texts, strict=True)
            for line in read_score_lines(path, text)
        ]
        p_match = match_scores_to_pairs(lines, inputs.image_names)
        missing = [c for c in inputs.candidates if c.pair_id not in p_match]
        if missing:
            raise ScoresError(
                f"{len(missing)} of {len(inputs.candidates)} candidate pairs have no score in "
                f"{', '.join(map(str, self.paths))}: "
                f"{shorten([f'{c.name1} {c.name2}' for c in missing])}"
            )
        candidate_ids = {c.pair_id for c in inputs.candidates}
        return PairScores({k: v for k, v in p_match.items() if k in candidate_ids})
