"""Reconstruction accuracy against ground truth: pose AUC over all image pairs.

For every pair (i, j) of images with a ground-truth pose, the relative pose ``j_from_i`` of
the ground truth is compared with that of the model holding both images. A pair whose images
are not both registered in one model is a failure (infinite error), so a model that splits,
drops images or is split into several models is penalised, as the paper defines it.
Relative poses are invariant to a similarity transform of a whole model, so no alignment is
needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from numpy.typing import ArrayLike

from xdg_filter.evaluate.errors import EvaluationError

AUC_THRESHOLDS_DEG = (3, 5, 10, 30)
_MODEL_FILES = ("images.bin", "images.txt")


def is_model_number(name: str) -> bool:
    """A numbered model folder's name as COLMAP writes them: ASCII digits."""
    return name.isascii() and name.isdigit()


def read_models(path: str | Path) -> list[tuple[str, pycolmap.Reconstruction]]:
    """Read a COLMAP model folder, or a folder of numbered model folders (``sparse/0``, ...).

    Text and binary models both read. Returns ``(path, reconstruction)`` in numeric order.
    """
    path = Path(path)
    if not path.is_dir():
        raise EvaluationError(f"model path {path} is not a folder")
    if _is_model(path):
        folders = [path]
    else:
        # ASCII digits only: str.isdigit() also holds for '²', which int() refuses.
        numbered = [
            p for p in path.iterdir() if p.is_dir() and is_model_number(p.name) and _is_model(p)
        ]
        folders = sorted(numbered, key=lambda p: int(p.name))
    if not folders:
        raise EvaluationError(
            f"{path} is neither a COLMAP model (cameras, images, points3D as .bin or .txt) "
            "nor a folder of numbered models (0/, 1/, ...)"
        )
    models = []
    for folder in folders:
        try:
            models.append((str(folder), pycolmap.Reconstruction(str(folder))))
        except Exception as err:  # pycolmap raises ValueError/RuntimeError on a broken model
            raise EvaluationError(f"cannot read the COLMAP model in {folder}: {err}") from err
    return models


def _is_model(folder: Path) -> bool:
    return any((folder / name).is_file() for name in _MODEL_FILES)


def pose_auc(errors: ArrayLike, thresholds: Sequence[float]) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (in [0, 1]).

    The standard formula of SuperGlue/LightGlue/Doppelgangers++: sort the errors, recall of
    the i-th (0-based) is (i + 1) / n, prepend the point (0, 0), cut the curve at the
    threshold (holding the last recall below it) and integrate by trapezoids. Infinite errors
    (failures) never enter the area but count in n.
    """
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    if errors.size == 0:
        raise EvaluationError("no pose errors to summarise")
    if min(thresholds, default=1.0) <= 0:
        raise EvaluationError(f"AUC thresholds must be positive degrees; got {list(thresholds)}")
    recall = np.r_[0.0, np.arange(1, errors.size + 1) / errors.size]
    errors = np.r_[0.0, errors]
    aucs = []
    for threshold in thresholds:
        last = int(np.searchsorted(errors, threshold))
        e = np.r_[errors[:last], threshold]
        r = np.r_[recall[:last], recall[last - 1]]
        aucs.append(float(np.sum(np.diff(e) * (r[1:] + r[:-1]) / 2.0) / threshold))
    return aucs


def _poses(rec: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """image name -> (R, t) of cam_from_world, for the registered images."""
    poses = {}
    for image in rec.images.values():
        if image.has_pose:
            pose = image.cam_from_world()  # a method in pycolmap 4.2.1
            poses[image.name] = (pose.rotation.matrix(), np.asarray(pose.translation))
    return poses


def _angle_between_rotations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``a^T b`` for stacks of rotations (K, 3, 3)."""
    d = np.einsum("kji,kjl->kil", a, b)
    cos = (np.trace(d, axis1=1, axis2=2) - 1.0) / 2.0
    # |sin| from the skew part: stable for small angles, where arccos(cos) is not.
    skew = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]])
    sin = np.linalg.norm(skew, axis=0) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def _angle_between_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees between vectors (K, 3); 0 when either is zero (no baseline)."""
    sin = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(sin, np.einsum("ki,ki->k", a, b)))


def _relative(r: np.ndarray, t: np.ndarray, i: int, js: np.ndarray):
    """``j_from_i`` for one i and many j: R_j R_i^T and t_j - R_j R_i^T t_i."""
    rotation = r[js] @ r[i].T
    return rotation, t[js] - rotation @ t[i]


@dataclass(frozen=True)
class ModelSummary:
    path: str
    registered: int  # images with a pose in this model
    registered_in_gt: int  # of those, images the ground truth knows (matched by name)


@dataclass(frozen=True)
class ModelEvaluation:
    """Pose AUC in percent per threshold (degrees), with what was matched and what was not."""

    auc: dict[float, float]
    images_total: int  # ground-truth images with a pose: the n of the n(n-1)/2 pairs
    registered: int  # of those, images registered in at least one model
    models: tuple[ModelSummary, ...]
    unknown_images: int  # model images whose name the ground truth lacks: ignored
    num_pairs: int
    failed_pairs: int  # pairs without both images in one model: infinite error

    def to_json(self) -> dict[str, object]:
        return {
            "auc": {f"{t:g}": v for t, v in self.auc.items()},
            "registered": self.registered,
            "images_total": self.images_total,
            "models": [
                {"path": m.path, "registered": m.registered, "registered_in_gt": m.registered_in_gt}
                for m in self.models
            ],
            "unknown_images": self.unknown_images,
            "num_pairs": self.num_pairs,
            "failed_pairs": self.failed_pairs,
        }


def pair_errors(
    gt: pycolmap.Reconstruction, models: Sequence[pycolmap.Reconstruction]
) -> np.ndarray:
    """Pose error in degrees of every pair i < j of ground-truth images (name order), inf = failed.

    error = max(angle of R_gt^T R_est, angle between t_gt and t_est) for the relative poses
    ``j_from_i``. When several models hold both images (COLMAP models may overlap), the one
    with the most registered images is used, the earlier one on a tie.
    """
    gt_poses = _poses(gt)
    names = sorted(gt_poses)
    index = {name: k for k, name in enumerate(names)}
    n = len(names)
    if n < 2:
        raise EvaluationError(f"the ground truth has {n} image(s) with a pose: no pairs to score")
    r_gt = np.stack([gt_poses[name][0] for name in names])
    t_gt = np.stack([gt_poses[name][1] for name in names])

    model_poses = [_poses(rec) for rec in models]
    priority = sorted(range(len(models)), key=lambda m: -len(model_poses[m]))
    # Per model (in priority order): which ground-truth images it holds, and their poses.
    held = np.zeros((len(models), n), dtype=bool)
    r_est = np.tile(np.eye(3), (len(models), n, 1, 1))
    t_est = np.zeros((len(models), n, 3))
    for row, m in enumerate(priority):
        for name, (r, t) in model_poses[m].items():
            if name in index:
                held[row, index[name]] = True
                r_est[row, index[name]], t_est[row, index[name]] = r, t

    errors = []
    for i in range(n - 1):
        js = np.arange(i + 1, n)
        error = np.full(js.size, np.inf)
        both = held[:, i, None] & held[:, js]  # (models, pairs)
        found = both.any(axis=0)
        if found.any():
            model = np.argmax(both, axis=0)[found]  # first model in priority order
            j = js[found]
            rot_gt, trans_gt = _relative(r_gt, t_gt, i, j)
            rot_est = r_est[model, j] @ np.transpose(r_est[model, i], (0, 2, 1))
            trans_est = t_est[model, j] - np.einsum("kab,kb->ka", rot_est, t_est[model, i])
            error[found] = np.maximum(
                _angle_between_rotations(rot_gt, rot_est),
                _angle_between_vectors(trans_gt, trans_est),
            )
        errors.append(error)
    return np.concatenate(errors)


def evaluate_reconstructions(
    gt: pycolmap.Reconstruction,
    models: Sequence[tuple[str, pycolmap.Reconstruction]],
    thresholds: Sequence[float] = AUC_THRESHOLDS_DEG,
) -> ModelEvaluation:
    """Pose AUC (percent) of ``models`` (``(label, reconstruction)``) against ``gt``.

    Images are matched by name. Ground-truth images missing from every model make their pairs
    fail; model images the ground truth lacks are ignored and counted. Models that share no
    image name with the ground truth at all are an error (the wrong ground truth, most likely).
    """
    gt_names = set(_poses(gt))
    summaries, registered, unknown = [], set(), set()
    for label, rec in models:
        names = set(_poses(rec))
        summaries.append(ModelSummary(label, len(names), len(names & gt_names)))
        registered |= names & gt_names
        unknown |= names - gt_names
    if unknown and not registered:
        raise EvaluationError(
            f"no image of the model(s) is in the ground truth: model images such as "
            f"{', '.join(sorted(unknown)[:3])}; ground-truth images such as "
            f"{', '.join(sorted(gt_names)[:3])}"
        )
    errors = pair_errors(gt, [rec for _, rec in models])
    aucs = pose_auc(errors, thresholds)
    return ModelEvaluation(
        auc={float(t): 100.0 * a for t, a in zip(thresholds, aucs, strict=True)},
        images_total=len(gt_names),
        registered=len(registered),
        models=tuple(summaries),
        unknown_images=len(unknown),
        num_pairs=int(errors.size),
        failed_pairs=int(np.isinf(errors).sum()),
    )


def evaluate_model(
    gt_path: str | Path,
    model_path: str | Path,
    thresholds: Sequence[float] = AUC_THRESHOLDS_DEG,
) -> ModelEvaluation:
    """``evaluate_reconstructions`` on folders: ``gt_path`` is one model, ``model_path`` any."""
    ground_truth = read_models(gt_path)
    if len(ground_truth) != 1:
        raise EvaluationError(
            f"the ground truth must be one model; {gt_path} holds {len(ground_truth)}"
        )
    return evaluate_reconstructions(ground_truth[0][1], read_models(model_path), thresholds)
