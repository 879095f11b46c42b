"""Threshold sweep: what each tau would remove, and what the match graph would become.

No mapping: only the graph of kept pairs, so a user can choose tau before committing to it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from xdg_filter.evaluate.errors import EvaluationError
from xdg_filter.graph import component_labels

DEFAULT_TAUS = tuple(np.round(np.arange(0.05, 1.0, 0.05), 2).tolist())


@dataclass(frozen=True)
class SweepRow:
    """The graph after removing every scored pair with p_match < tau."""

    tau: float
    removed: int
    kept: int
    component_sizes: tuple[int, ...]  # largest first; isolated images count as size 1

    @property
    def num_components(self) -> int:
        return len(self.component_sizes)

    def to_json(self) -> dict[str, object]:
        return {
            "tau": self.tau,
            "removed": self.removed,
            "kept": self.kept,
            "components": self.num_components,
            "component_sizes": list(self.component_sizes),
        }


def sweep_thresholds(
    image_ids: ArrayLike,
    pairs: ArrayLike,
    p_match: ArrayLike,
    taus: Sequence[float] = DEFAULT_TAUS,
    always_kept: ArrayLike | None = None,
) -> list[SweepRow]:
    """One row per tau (in the order given) for scored ``pairs`` (E, 2) of image ids.

    ``image_ids``: every image of the graph, so an image that loses all its pairs shows as a
    component of size 1. ``always_kept``: pairs (K, 2) that no tau removes (for example
    candidates the scorer could not score, which the pipeline leaves untouched).
    """
    image_ids = np.asarray(image_ids, dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    p_match = np.asarray(p_match, dtype=np.float64)
    fixed = np.asarray([] if always_kept is None else always_kept, np.int64).reshape(-1, 2)
    if p_match.shape != (len(pairs),):
        raise EvaluationError(f"{len(pairs)} pairs but {p_match.size} scores")
    if image_ids.size == 0:
        raise EvaluationError("no images: nothing to sweep")
    sorted_ids = np.unique(image_ids)
    if sorted_ids.size != image_ids.size:
        raise EvaluationError("image ids must be unique")
    edges = np.concatenate([pairs, fixed])
    where = np.minimum(np.searchsorted(sorted_ids, edges), sorted_ids.size - 1)
    known = sorted_ids[where] == edges
    if not known.all():
        raise EvaluationError(f"a pair names image id {int(edges[~known][0])}, not in image_ids")
    node_pairs, node_fixed = where[: len(pairs)], where[len(pairs) :]

    # Descending tau keeps ever more pairs, so the components only merge: contract the
    # components found so far and add just the pairs that the lower tau newly keeps. Each pair
    # enters the union-find once over the whole sweep.
    order = np.argsort(-np.asarray(taus, dtype=np.float64), kind="stable")
    by_score = np.argsort(-p_match, kind="stable")
    component = np.arange(sorted_ids.size)  # component of each node, relabelled 0..C-1
    new_edges = [node_fixed]
    added = 0
    rows: dict[int, SweepRow] = {}
    for k in order:
        tau = float(taus[k])
        keep_now = int(np.sum(p_match >= tau))
        new_edges.append(node_pairs[by_score[added:keep_now]])
        added = keep_now
        edges_now = component[np.concatenate(new_edges)]
        component = component_labels(range(int(component.max()) + 1), edges_now)[component]
        new_edges = []
        sizes = np.sort(np.bincount(component))[::-1]
        rows[k] = SweepRow(tau, len(pairs) - keep_now, keep_now, tuple(sizes.tolist()))
    return [rows[k] for k in range(len(taus))]


def format_sweep_table(rows: Sequence[SweepRow], show_sizes: int = 5) -> str:
    """A plain-text table, one line per tau, for the terminal."""
    header = f"{'tau':>6}  {'removed':>8}  {'kept':>8}  {'components':>10}  largest components"
    lines = [header]
    for row in rows:
        sizes = ", ".join(str(s) for s in row.component_sizes[:show_sizes])
        if row.num_components > show_sizes:
            sizes += ", ..."
        lines.append(
            f"{row.tau:>6.3g}  {row.removed:>8}  {row.kept:>8}  {row.num_components:>10}  {sizes}"
        )
    return "\n".join(lines)
