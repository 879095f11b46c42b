"""``xdg-filter demo``: build the demo scene and run the whole job on it, end to end."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pycolmap

from xdg_filter.demo.build import DemoScene, build_demo, write_known_scores
from xdg_filter.demo.fold import FoldReport, fold_report
from xdg_filter.demo.scene import SceneOptions
from xdg_filter.pipeline import FilterOptions, run
from xdg_filter.report import Report
from xdg_filter.scorers import Scorer
from xdg_filter.scorers.file import FileScorer
from xdg_filter.scorers.geometric import GeometricScorer


@dataclass
class DemoResult:
    scene: DemoScene
    report: Report
    unfiltered: FoldReport
    filtered: FoldReport

    @property
    def repaired(self) -> bool:
        return self.unfiltered.folded and self.filtered.correct


def read_models(mapping) -> list[pycolmap.Reconstruction]:
    return [pycolmap.Reconstruction(str(model.path)) for model in mapping.models]


def run_demo(
    folder: Path,
    scorer: Scorer | None = None,
    *,
    seed: int = 0,
    known_answer: bool = False,
    progress=lambda message: None,
    show_progress: bool = True,
    report_dir: Path | None = None,
) -> DemoResult:
    """Build the scene in ``folder``, filter it with ``scorer``, map before and after.

    ``scorer`` defaults to the weight-free geometric scorer, which needs only the database;
    ``known_answer=True`` applies the renderer's ground truth through a score file instead.
    ``report_dir``: write the HTML report there (:func:`xdg_filter.html_report.write_report`).
    """
    progress(f"rendering the demo scene and matching it with pycolmap SIFT in {folder}")
    scene = build_demo(folder, SceneOptions(seed=seed))
    if known_answer:
        known = folder / "known_scores.tsv"
        write_known_scores(scene, known)
        scorer = FileScorer([known], note="the generator's known answer, applied with --scores")
    elif scorer is None:
        scorer = GeometricScorer()
    options = FilterOptions(
        database=scene.database_path,
        images=scene.image_path,
        then_map=True,
        compare=True,
        output=folder / "sparse",
        num_threads=2,
        seed=0,
        progress=show_progress,
        run_info={"demo_seed": seed},
    )
    report = run(options, scorer, progress=progress)
    if report_dir is not None:
        from xdg_filter.html_report import write_report

        progress(f"writing the HTML report into {report_dir}")
        write_report(report, scene.image_path, report_dir)
    return DemoResult(
        scene,
        report,
        unfiltered=fold_report(read_models(report.mapping_unfiltered), scene),
        filtered=fold_report(read_models(report.mapping), scene),
    )
