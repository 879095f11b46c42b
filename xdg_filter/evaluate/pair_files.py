"""Reading what a pairwise evaluation compares: labelled pair lists and score TSVs.

Labels and scores are matched by the *unordered* pair of image names, never by row position
(the Doppelgangers code aligns ``.npy`` files by row, so one dropped pair shifts every later
score onto the wrong pair).
"""

from __future__ import annotations

import io
import math
import pickle
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from xdg_filter.evaluate.errors import EvaluationError, ScoresMismatch
from xdg_filter.scorers.file import read_score_lines

if TYPE_CHECKING:
    from xdg_filter.colmap.database import CandidatePair

PairKey = tuple[str, str]

_SHOWN = 5  # how many offending names or pairs an error message lists


def pair_key(name1: str, name2: str) -> PairKey:
    """The order-free key of a pair: its two image names, sorted."""
    return (name1, name2) if name1 <= name2 else (name2, name1)


@dataclass(frozen=True)
class LabelledPair:
    """One ground-truth row: ``label`` 1 = same surface (keep), 0 = doppelganger (remove)."""

    name1: str
    name2: str
    label: int
    source: str  # "file:line" or "file:row", for error messages

    @property
    def key(self) -> PairKey:
        return pair_key(self.name1, self.name2)


def read_labelled_pairs(path: str | Path) -> list[LabelledPair]:
    """Read labelled pairs from a text file or a Doppelgangers/XDG ``.npy`` pair list.

    Text: one ``image1 image2 label`` per line, whitespace-separated (tab-separated if the line
    has a tab, so names may contain spaces); extra columns are ignored; ``#`` comment lines and
    blank lines are skipped. ``.npy``: rows ``[img0, img1, label, ...]`` with 3 or more columns.

    Every row is one sample, as in the paper's protocol, so an identical duplicate row counts
    twice; the same pair with two different labels is an error.
    """
    path = Path(path)
    if not path.exists():
        raise EvaluationError(f"labelled pair file {path} does not exist")
    if not path.is_file():  # a folder, a device, a FIFO (reading one would block)
        raise EvaluationError(f"labelled pair file {path} is not a regular file")
    rows = _npy_rows(path) if path.suffix.lower() == ".npy" else _text_rows(path)
    pairs = [_labelled_pair(fields, source) for fields, source in rows]
    if not pairs:
        raise EvaluationError(f"{path} holds no labelled pairs")
    _check_consistent_labels(pairs)
    return pairs


def _text_rows(path: Path) -> Iterable[tuple[Sequence[object], str]]:
    try:
        with open(path, encoding="utf-8-sig") as file:
            for number, raw in enumerate(file, start=1):
                line = raw.strip()
                if not line or line.startswith("#"):
                    continue
                fields = line.split("\t") if "\t" in line else line.split()
                yield [f.strip() for f in fields], f"{path}:{number}"
    except UnicodeDecodeError as err:
        raise EvaluationError(
            f"{path}: not UTF-8 text (expected lines 'image1 image2 label', with or without a "
            "BOM, or a .npy pair list named *.npy)"
        ) from err
    except OSError as err:
        raise EvaluationError(f"{path}: cannot read ({err.strerror or err})") from err


def _npy_rows(path: Path) -> list[tuple[Sequence[object], str]]:
    array = load_pair_list_npy(path)
    if array.ndim != 2 or array.shape[1] < 3:
        raise EvaluationError(
            f"{path}: a pair list needs rows [img0, img1, label, ...] (2-D, 3+ columns); "
            f"this array has shape {array.shape}"
        )
    return [(row, f"{path}:row {k}") for k, row in enumerate(array.tolist())]


def _labelled_pair(fields: Sequence[object], source: str) -> LabelledPair:
    if len(fields) < 3:
        raise EvaluationError(
            f"{source}: expected 'image1 image2 label', got {len(fields)} field(s)"
        )
    name1, name2 = (_image_name(f, source) for f in fields[:2])
    if name1 == name2:
        raise EvaluationError(f"{source}: a pair of an image with itself ({name1})")
    return LabelledPair(name1, name2, _label(fields[2], source), source)


def _image_name(value: object, source: str) -> str:
    if isinstance(value, bytes):
        try:
            value = value.decode("utf-8")
        except UnicodeDecodeError as err:
            raise EvaluationError(f"{source}: image name {value!r} is not UTF-8 text") from err
    if not isinstance(value, str) or not value:
        raise EvaluationError(f"{source}: image name {value!r} is not a non-empty string")
    return value


def _label(value: object, source: str) -> int:
    try:
        number = float(value)  # type: ignore[arg-type]  # "1", 1, 1.0, np.int64(1), True
    except (TypeError, ValueError):
        number = math.nan
    if number not in (0.0, 1.0):
        raise EvaluationError(
            f"{source}: label {value!r} is not 0 (doppelganger) or 1 (same surface)"
        )
    return int(number)


def _check_consistent_labels(pairs: Sequence[LabelledPair]) -> None:
    first: dict[PairKey, LabelledPair] = {}
    for pair in pairs:
        seen = first.setdefault(pair.key, pair)
        if seen.label != pair.label:
            raise EvaluationError(
                f"{pair.source}: pair {pair.name1} {pair.name2} is labelled {pair.label}, "
                f"but {seen.source} labels it {seen.label}"
            )


# --- .npy pair lists -----------------------------------------------------------------------
#
# The Doppelgangers pair lists mix strings and integers, so numpy saved them as object arrays,
# which are pickles; np.load(allow_pickle=True) on a downloaded file can run arbitrary code.
# We never call it. Plain (string or numeric) arrays load with allow_pickle=False; object arrays
# go through an unpickler that can build only numpy arrays, dtypes and scalars, plus the
# str/int/float/list/tuple values pickle builds without looking up any global. Anything else in
# the pickle (os.system, builtins.eval, a custom class) is refused before it runs.

_NUMPY_GLOBALS = frozenset(
    {
        # numpy >= 2 writes numpy._core, numpy 1.x wrote numpy.core.
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
    }
)
_CELL_TYPES = (str, bytes, int, float, bool, np.generic)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> object:
        if (module, name) not in _NUMPY_GLOBALS:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        return super().find_class(module, name)


def load_pair_list_npy(path: str | Path) -> np.ndarray:
    """Load a ``.npy`` pair list without ever executing arbitrary pickled code.

    First ``np.load(allow_pickle=False)``. If the file is an object array (a pickle), it is
    read by a restricted unpickler that resolves only numpy's own array, dtype and scalar
    constructors, and the result must be an array whose cells are strings or numbers.
    """
    path = Path(path)
    try:
        loaded = np.load(path, allow_pickle=False)
    except ValueError as err:
        if "allow_pickle" not in str(err):
            raise EvaluationError(f"{path}: not a readable .npy file ({err})") from err
    except Exception as err:  # EOFError (empty), BadZipFile, TokenError (header): the file's fault
        raise EvaluationError(f"{path}: not a readable .npy file ({err})") from err
    else:
        if not isinstance(loaded, np.lib.npyio.NpzFile):
            return loaded
        with loaded:
            names = ", ".join(loaded.files)
        raise EvaluationError(
            f"{path}: a .npz archive (arrays: {names}), not a .npy array; save the pair list "
            "with np.save"
        )

    # np.load also says "allow_pickle" for a bare pickle or any non-.npy file: check the header.
    with open(path, "rb") as file:
        try:
            version = np.lib.format.read_magic(file)
            if version == (1, 0):
                _, _, dtype = np.lib.format.read_array_header_1_0(file)
            elif version == (2, 0):
                _, _, dtype = np.lib.format.read_array_header_2_0(file)
            else:
                raise ValueError(f"format version {version} is not supported")
        except ValueError as err:
            raise EvaluationError(f"{path}: not a readable .npy file ({err})") from err
        if not dtype.hasobject:
            raise EvaluationError(f"{path}: not a readable .npy file (dtype {dtype})")
        payload = file.read()
    try:
        # latin1: pair lists pickled by Python 2 hold byte strings (numpy's own advice).
        array = _NumpyOnlyUnpickler(io.BytesIO(payload), encoding="latin1").load()
    except Exception as err:  # any failure of an untrusted pickle is the file's fault
        raise EvaluationError(
            f"{path}: object array that is not a plain table of names and labels, refused "
            f"without running it ({err})"
        ) from err
    if not isinstance(array, np.ndarray):
        raise EvaluationError(f"{path}: holds a {type(array).__name__}, not an array")
    bad = [cell for cell in array.ravel().tolist() if not isinstance(cell, _CELL_TYPES)]
    if bad:
        raise EvaluationError(
            f"{path}: cells must be strings or numbers; found {type(bad[0]).__name__}"
        )
    return array


# --- scores --------------------------------------------------------------------------------


def read_scores_tsv(path: str | Path) -> dict[PairKey, float]:
    """Read p(match) per unordered image-name pair from a score TSV.

    The project's exchange format (``image1 image2 p_match inliers pair_id``, tab-separated),
    parsed by ``xdg_filter.scorers.file.read_score_lines``: columns found by the header's names,
    extra columns ignored, ``#`` comments and blank lines skipped; its errors are
    ``ScoresError``s naming the line. A pair listed twice (in either order) with two different
    scores is an error here.
    """
    scores: dict[PairKey, float] = {}
    where: dict[PairKey, str] = {}
    for line in read_score_lines(Path(path)):
        key = pair_key(line.image1, line.image2)
        if key in scores and scores[key] != line.p_match:
            raise ScoresMismatch(
                f"{line.where}: pair {line.image1} {line.image2} scored {line.p_match} here "
                f"but {scores[key]} at {where[key]}"
            )
        scores[key], where[key] = line.p_match, line.where
    if not scores:
        raise ScoresMismatch(f"{path} holds no scores")
    return scores


def match_scores(
    labelled: Sequence[LabelledPair], scores: Mapping[PairKey, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Align labels with scores by unordered name pair: ``(labels, p_match)``, both shape (N,).

    Scores for pairs without a label are ignored. A labelled pair without a score is an error
    that lists which image names the scores never mention and which known pairs are missing.
    """
    labels = np.array([p.label for p in labelled], dtype=np.int64)
    missing = [p for p in labelled if p.key not in scores]
    if missing:
        known = {name for key in scores for name in key}
        unknown = sorted({n for p in missing for n in (p.name1, p.name2) if n not in known})
        unscored = [p for p in missing if p.name1 in known and p.name2 in known]
        parts = []
        if unknown:
            parts.append(
                f"{len(unknown)} image name(s) appear in no scored pair: {_listing(unknown)}"
            )
        if unscored:
            shown = [f"{p.name1} {p.name2} ({p.source})" for p in unscored]
            parts.append(
                f"{len(unscored)} pair(s) of known images have no score: {_listing(shown)}"
            )
        raise ScoresMismatch(
            f"{len(missing)} of {len(labelled)} labelled pairs have no score; " + "; ".join(parts)
        )
    p_match = np.array([scores[p.key] for p in labelled], dtype=np.float64)
    return labels, p_match


def scores_by_name(
    candidates: Iterable[CandidatePair], p_match: Mapping[int, float]
) -> dict[PairKey, float]:
    """Re-key a scorer's ``PairScores.p_match`` (by pair_id) by unordered image-name pair.

    Candidates the scorer did not score are left out, so ``match_scores`` reports them.
    """
    return {
        pair_key(c.name1, c.name2): float(p_match[c.pair_id])
        for c in candidates
        if c.pair_id in p_match
    }


def _listing(items: Sequence[str]) -> str:
    more = f", ... ({len(items) - _SHOWN} more)" if len(items) > _SHOWN else ""
    return ", ".join(items[:_SHOWN]) + more
