"""``xdg-filter demo``: build the demo scene and run the whole job on it, end to end."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pycolmap

from xdg_filter.demo.build import DemoScene, build_demo, write_known_scores
from xdg_filter.demo.fold import FoldReport, fold_report
from xdg_filter.demo.objects import OBJECT_KINDS, ObjectSceneOptions
from xdg_filter.demo.scene import SceneOptions
from xdg_filter.pipeline import FilterOptions, run
from xdg_filter.report import Report
from xdg_filter.scorers import Scorer
from xdg_filter.scorers.file import FileScorer
from xdg_filter.scorers.weight_free import WeightFreeScorer


@dataclass
class DemoResult:
    scene: DemoScene
    report: Report
    unfiltered: FoldReport
    filtered: FoldReport

    @property
    def repaired(self) -> bool:
        """Folded before; after, one model with every camera in place (a fold taken apart
        into separate models is not a repair)."""
        return self.unfiltered.folded and self.filtered.one_model


def read_models(mapping) -> list[pycolmap.Reconstruction]:
    return [pycolmap.Reconstruction(str(model.path)) for model in mapping.models]


def run_demo(
    folder: Path,
    scorer: Scorer | None = None,
    *,
    seed: int = 0,
    scene_name: str = "street",
    known_answer: bool = False,
    progress=lambda message: None,
    show_progress: bool = True,
    report_dir: Path | None = None,
) -> DemoResult:
    """Build the scene in ``folder``, filter it with ``scorer``, map before and after.

    ``scene_name``: ``street`` (the default) or one of the tabletop kinds of
    :mod:`xdg_filter.demo.objects`. ``scorer`` defaults to the weight-free default of
    ``--scorer auto`` (the conflict scorer at these sizes); ``known_answer=True`` applies the
    renderer's ground truth
    through a score file instead.
    ``report_dir``: write the HTML report there (:func:`xdg_filter.html_report.write_report`).
    """
    if scene_name != "street" and scene_name not in OBJECT_KINDS:
        raise ValueError(f"unknown scene {scene_name!r}; choose street or one of {OBJECT_KINDS}")
    progress(f"rendering the {scene_name} scene and matching it with pycolmap SIFT in {folder}")
    options = (
        SceneOptions(seed=seed)
        if scene_name == "street"
        else ObjectSceneOptions(kind=scene_name, seed=seed)
    )
    scene = build_demo(folder, options)
    if known_answer:
        known = folder / "known_scores.tsv"
        write_known_scores(scene, known)
        scorer = FileScorer([known], note="the generator's known answer, applied with --scores")
    elif scorer is None:
        # The weight-free default, as `xdg-filter DB` without weights runs it.
        scorer = WeightFreeScorer()
    options = FilterOptions(
        database=scene.database_path,
        images=scene.image_path,
        then_map=True,
        compare=True,
        output=folder / "sparse",
        num_threads=1,  # the same models on every run (and the scorer maps on one thread)
        seed=0,
        progress=show_progress,
        run_info={"demo_seed": seed, "demo_scene": scene_name},
        report=report_dir,
    )
    report = run(options, scorer, progress=progress)
    return DemoResult(
        scene,
        report,
        unfiltered=fold_report(read_models(report.mapping_unfiltered), scene),
        filtered=fold_report(read_models(report.mapping), scene),
    )
