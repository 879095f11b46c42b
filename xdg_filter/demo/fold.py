"""Tell a folded reconstruction of the demo scene from a correct one.

Each model is aligned to the ground-truth rendering poses by a similarity transform and its
camera centres are compared with the true ones. In a correct model every centre lands where
it was rendered. In a folded model the images of one copy are registered at the other copy's
place: no similarity can put both copies back, so centres stay units off, and those
images sit closer to their *twin place* (true centre moved by the copy translation) than to
their true place.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import pycolmap

from xdg_filter.demo.build import DemoScene

# A camera centre further than this fraction of the copy offset from its true place, after
# alignment, is misplaced. Measured on seeds 0-4 (offset 6 units): correct models had a
# largest error of 0.003-0.012 units, folded ones a median error of 2.76 units.
DEFAULT_TOLERANCE = 0.1


@dataclass(frozen=True)
class ModelFold:
    """How one reconstruction compares with the ground truth."""

    index: int
    num_reg_images: int
    num_per_copy: dict[str, int]  # registered images by the copy they mostly see ('-': none)
    center_errors: dict[str, float]  # by image name, world units, after alignment
    num_at_twin_place: int  # images registered nearer their twin place than their own
    tolerance: float  # world units

    @property
    def max_center_error(self) -> float:
        return max(self.center_errors.values())

    @property
    def median_center_error(self) -> float:
        return float(np.median(list(self.center_errors.values())))

    @property
    def is_correct(self) -> bool:
        return self.max_center_error <= self.tolerance and self.num_at_twin_place == 0

    @property
    def sees_both_copies(self) -> bool:
        return self.num_per_copy.get("A", 0) > 0 and self.num_per_copy.get("B", 0) > 0

    @property
    def is_folded(self) -> bool:
        return self.sees_both_copies and not self.is_correct


@dataclass(frozen=True)
class FoldReport:
    models: list[ModelFold]
    num_images: int

    @property
    def folded(self) -> bool:
        """Some model registers images of both copies and puts some at the wrong place."""
        return any(model.is_folded for model in self.models)

    @property
    def correct(self) -> bool:
        """Every model is correct (separate models for the two copies are correct too: a
        repair needs :attr:`one_model`)."""
        return bool(self.models) and all(model.is_correct for model in self.models)

    @property
    def one_model(self) -> bool:
        """One model with every camera in place: what a repair must give (a fold taken apart
        into separate models is not repaired). pycolmap's mapper can also make a second model
        of images the first already holds (the near-symmetric box, seed 5: 32 + 7 of 32
        images); such a model adds nothing and splits nothing, so one model holding every
        registered image counts as one model."""
        if not self.correct:
            return False
        registered = set().union(*(m.center_errors for m in self.models))
        return any(set(m.center_errors) == registered for m in self.models)

    @property
    def verdict(self) -> str:
        """FOLDED; correct (one model, every camera in place); split (every camera in place,
        in several models); misplaced (some camera off, not at its twin's place); no model
        (nothing registered)."""
        if not self.models:
            return "no model"
        if self.folded:
            return "FOLDED"
        if not self.correct:
            return "misplaced"
        return "correct" if self.one_model else "split"

    def summary(self) -> str:
        lines = [f"{self.verdict}: {len(self.models)} model(s) of {self.num_images} images"]
        for m in self.models:
            copies = " ".join(f"{k}={v}" for k, v in sorted(m.num_per_copy.items()))
            lines.append(
                f"  model {m.index}: {m.num_reg_images} images ({copies}), centre error "
                f"median {m.median_center_error:.3f} max {m.max_center_error:.3f}, "
                f"{m.num_at_twin_place} at their twin's place"
            )
        return "\n".join(lines)


def similarity_from_poses(
    R_est: np.ndarray, c_est: np.ndarray, R_true: np.ndarray, c_true: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, rotation, translation) with ``c_true ~ scale * rotation @ c_est + translation``.

    The rotation comes from the camera orientations (``R_true_i^T R_est_i``, chordal mean), so
    it is defined even when the camera centres are nearly collinear, as on a street walk.
    """
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", R_true, R_est))
    rotation = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    est = (c_est - c_est.mean(0)) @ rotation.T
    true = c_true - c_true.mean(0)
    scale = float((est * true).sum() / max((est * est).sum(), 1e-12))
    translation = c_true.mean(0) - scale * rotation @ c_est.mean(0)
    return scale, rotation, translation


def _aligned_errors(names, poses, demo: DemoScene, fit_names) -> tuple[np.ndarray, np.ndarray]:
    """Aligned centres of ``names`` (fit on ``fit_names``) and their true centres."""
    fit = [names.index(n) for n in fit_names]
    R_est = np.stack([poses[n][0] for n in names])
    c_est = np.stack([poses[n][1] for n in names])
    R_true = np.stack([demo.images[n].cam_from_world.rotation.matrix() for n in names])
    c_true = np.stack([demo.images[n].center for n in names])
    scale, rotation, translation = similarity_from_poses(
        R_est[fit], c_est[fit], R_true[fit], c_true[fit]
    )
    return scale * c_est @ rotation.T + translation, c_true


def fold_model(
    index: int, reconstruction: pycolmap.Reconstruction, demo: DemoScene, tolerance: float
) -> ModelFold:
    poses = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        poses[image.name] = (image.cam_from_world().rotation.matrix(), image.projection_center())
    names = sorted(poses)
    copies = {n: demo.images[n].copy or "-" for n in names}
    aligned, true = _aligned_errors(names, poses, demo, names)
    errors = np.linalg.norm(aligned - true, axis=1)

    # Twin test: align on the copy with more images, then ask where the other copy's images
    # landed: nearer its own place or the place of its twin on the other copy?
    per_copy = {c: [n for n in names if copies[n] == c] for c in ("A", "B")}
    major = max(per_copy, key=lambda c: len(per_copy[c]))
    minor = "B" if major == "A" else "A"
    num_at_twin = 0
    if len(per_copy[major]) >= 2 and per_copy[minor]:
        aligned, true = _aligned_errors(names, poses, demo, per_copy[major])
        for i, name in enumerate(names):
            if copies[name] == minor:
                own = np.linalg.norm(aligned[i] - true[i])
                twin = np.linalg.norm(aligned[i] - demo.twin_place(true[i][None], minor)[0])
                num_at_twin += int(twin < own)
    counts = {c: sum(1 for n in names if copies[n] == c) for c in set(copies.values())}
    return ModelFold(
        index=index,
        num_reg_images=len(names),
        num_per_copy=counts,
        center_errors={n: float(e) for n, e in zip(names, errors, strict=True)},
        num_at_twin_place=num_at_twin,
        tolerance=tolerance,
    )


def fold_report(
    reconstructions: Mapping[int, pycolmap.Reconstruction] | Iterable[pycolmap.Reconstruction],
    ground_truth: DemoScene,
    tolerance: float = DEFAULT_TOLERANCE,
) -> FoldReport:
    """Compare mapping output (``incremental_mapping``'s dict, or a list) with the truth.

    ``tolerance`` is a fraction of the distance between the two copies: the median distance
    from a camera centre to its twin place (the street: the copy offset).
    """
    if isinstance(reconstructions, Mapping):
        items = sorted(reconstructions.items())
    else:
        items = list(enumerate(reconstructions))
    centers = np.stack([image.center for image in ground_truth.images.values()])
    shift = np.linalg.norm(ground_truth.twin_place(centers, "A") - centers, axis=1)
    units = tolerance * float(np.median(shift))
    models = [
        fold_model(i, rec, ground_truth, units) for i, rec in items if rec.num_reg_images() > 0
    ]
    return FoldReport(models, num_images=len(ground_truth.images))
