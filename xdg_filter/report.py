"""The report of one filter run: a one-screen summary for people, one JSON object for scripts."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from xdg_filter.colmap.database import CandidatePair, PairListing
from xdg_filter.colmap.edit import EditResult, undo_command
from xdg_filter.colmap.mapping import MappingResult
from xdg_filter.errors import clip, clip_words
from xdg_filter.graph import Components

SCHEMA_VERSION = 1
NAME_WIDTH = 120  # the summary's pair lines; the JSON has every name whole


@dataclass
class Report:
    database: Path
    scorer: str
    threshold: float
    min_inliers: int
    dry_run: bool
    remove_mode: str
    delete_matches: bool
    listing: PairListing
    p_match: dict[int, float]
    unscored: dict[int, str]
    removed: list[CandidatePair]
    image_names: dict[int, str]
    components_before: Components
    components_after: Components
    edit: EditResult | None = None
    mapping: MappingResult | None = None
    mapping_unfiltered: MappingResult | None = None
    outputs: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    scorer_note: str = ""
    scorer_details: dict = field(default_factory=dict)
    mapping_error: str | None = None  # the mapper failed after the edit (exit code 12)
    sweep_rows: list | None = None  # the tau sweep the HTML report drew (computed once)

    @property
    def kept(self) -> int:
        return len(self.listing.candidates) - len(self.removed)

    def graph_json(self, components: Components) -> dict:
        return {
            "components": components.sizes,
            "isolated": [self.image_names[i] for i in components.isolated],
        }

    def to_json(self) -> dict:
        candidates = {c.pair_id: c for c in self.listing.candidates}
        report = {
            "schema_version": SCHEMA_VERSION,
            "database": str(self.database),
            "scorer": self.scorer,
            "scorer_details": self.scorer_details,
            "threshold": self.threshold,
            "min_inliers": self.min_inliers,
            "dry_run": self.dry_run,
            "remove_mode": self.remove_mode,
            "delete_matches": self.delete_matches,
            "images_total": len(self.image_names),
            "pairs": {
                "candidates": len(self.listing.candidates),
                "scored": len(self.p_match),
                "kept": self.kept,
                "removed": len(self.removed),
                "below_min_inliers": self.listing.below_min_inliers,
                "unverified": self.listing.unverified,
                "unscored": len(self.unscored),
            },
            "removed": [
                {
                    "image1": p.name1,
                    "image2": p.name2,
                    "pair_id": p.pair_id,
                    "inliers": p.num_inliers,
                    "p_match": round(self.p_match[p.pair_id], 6),
                }
                for p in self.removed
            ],
            "unscored": [
                {
                    "image1": candidates[k].name1,
                    "image2": candidates[k].name2,
                    "pair_id": k,
                    "reason": reason,
                }
                for k, reason in sorted(self.unscored.items())
            ],
            "graph": {
                "before": self.graph_json(self.components_before),
                "after": self.graph_json(self.components_after),
            },
            "edit": None
            if self.edit is None
            else {"run_id": self.edit.run_id, "undo_log": str(self.edit.undo_log)},
            "outputs": self.outputs,
            "warnings": self.warnings,
            "mapping_error": self.mapping_error,
            "timings": {k: round(v, 3) for k, v in self.timings.items()},
        }
        if self.mapping is not None:
            report["mapping"] = self.mapping.to_json()
        if self.mapping_unfiltered is not None:
            report["mapping_unfiltered"] = self.mapping_unfiltered.to_json()
        return report

    def summary(self) -> str:
        """The one-screen human summary (stderr)."""
        n = len(self.listing.candidates)
        lines = [f"xdg-filter: {self.database}"]
        lines.append(
            f"  scorer      {self.scorer}{f' ({self.scorer_note})' if self.scorer_note else ''}"
        )
        if self.scorer_details.get("looked_at"):
            lines.append(f"  evidence    {self.scorer_details['looked_at']}")
        lines.append(
            f"  pairs       {n} candidates (>= {self.min_inliers} inliers), "
            f"{self.listing.below_min_inliers} below --min-inliers left untouched"
        )
        verb = "would remove" if self.dry_run else "removed"
        lines.append(
            f"  decision    p(match) < {self.threshold:g}: kept {self.kept}, {verb} "
            f"{len(self.removed)}"
            + (f", {len(self.unscored)} unscored (kept)" if self.unscored else "")
        )
        for p in sorted(self.removed, key=lambda p: self.p_match[p.pair_id])[:5]:
            lines.append(
                f"      {clip(p.name1, NAME_WIDTH)}  {clip(p.name2, NAME_WIDTH)}  "
                f"p={self.p_match[p.pair_id]:.3f}  "
                f"inliers={p.num_inliers}"
            )
        if len(self.removed) > 5:
            lines.append(f"      ... {len(self.removed) - 5} more (--json lists them all)")
        lines.append(
            f"  graph       components before {fmt_sizes(self.components_before)}, "
            f"after {fmt_sizes(self.components_after)}"
        )
        if self.edit is not None:
            lines.append(
                f"  edit        {self.remove_mode}, run {self.edit.run_id} in {self.edit.undo_log}"
                f" (undo: {undo_command(self.database)})"
            )
        elif self.dry_run:
            lines.append("  edit        none (--dry-run): the database is unchanged")
        else:
            lines.append("  edit        none: nothing to remove")
        if self.mapping_unfiltered is not None:
            lines.append(f"  unfiltered  {fmt_mapping(self.mapping_unfiltered)}")
        if self.mapping is not None:
            label = "filtered" if self.mapping_unfiltered is not None else "mapping"
            lines.append(f"  {label:<11} {fmt_mapping(self.mapping)}")
            lines.append(f"              models in {self.mapping.output}")
        for key, path in self.outputs.items():
            lines.append(f"  wrote       {key}: {path}")
        if self.mapping_error:
            lines.append(f"  MAPPING     failed: {self.mapping_error}")
        for warning in self.warnings:
            lines.append(f"  WARNING     {warning}")
        return clip_words("\n".join(lines))  # a warning that quotes a name


def fmt_sizes(components: Components, limit: int = 8) -> str:
    sizes = [s for s in components.sizes if s > 1]
    isolated = len(components.isolated)
    text = " + ".join(map(str, sizes[:limit])) or "none"
    if len(sizes) > limit:
        text += f" + ... ({len(sizes)} in all)"
    if isolated:
        text += f" and {isolated} isolated image{'s' if isolated > 1 else ''}"
    return f"[{text}]"


def fmt_mapping(m: MappingResult) -> str:
    mre = [f"{x.mean_reprojection_error:.2f}" for x in m.models]
    return (
        f"{m.mapper}: {m.registered_text} registered ({m.registered_total}/{m.images_total} "
        f"images{f'; {m.in_several_models} in two models or more' if m.in_several_models else ''}"
        f"), {sum(x.points for x in m.models)} points, MRE {' / '.join(mre) or '-'} px, "
        f"{m.seconds:.1f} s"
    )
