"""Labelled training pairs: where they come from, checking their images, loading planned batches.

A *source* is an image root and a pair list relative to it: ``image1 image2 label`` text lines
or a Doppelgangers / XDG ``.npy`` list (rows ``[img0, img1, label, ...]``, extra columns
ignored), read by ``xdg_filter.evaluate.read_labelled_pairs``. Label 1 = same surface,
0 = doppelganger. Several sources concatenate, as the reference's ``image_dir`` / ``pair_path``
lists do.

Every image is decoded once before training starts and all failures are reported together.
The reference instead replaces a pair whose image fails by the next pair in the list, which
trains on (and validates against) the wrong label; here an image that fails later, mid-run, is
an error too, never a substitution.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from xdg_filter.errors import ImageError
from xdg_filter.evaluate import EvaluationError, read_labelled_pairs
from xdg_filter.model.preprocess import pil_resize, read_rgb
from xdg_filter.train.recipe import PlannedBatch

_SHOWN = 10  # unreadable images listed in an error message


@dataclass(frozen=True)
class PairSource:
    """One (image root, pair list) combination."""

    images_root: Path
    pairs: Path

    @classmethod
    def parse(cls, spec: str) -> PairSource:
        """``ROOT:LIST``, split at the last colon (so ``C:\\images:pairs.txt`` works)."""
        root, sep, pairs = spec.rpartition(":")
        if not sep or not root or not pairs:
            raise EvaluationError(f"pair source {spec!r} is not ROOT:LIST")
        return cls(Path(root), Path(pairs))

    def __str__(self) -> str:
        return f"{self.images_root}:{self.pairs}"


@dataclass(frozen=True)
class TrainingPair:
    image1: Path
    image2: Path
    label: int  # 1 = same surface, 0 = doppelganger
    source: str  # "list:line", for messages


def read_sources(sources: Iterable[PairSource]) -> list[TrainingPair]:
    """All labelled pairs of ``sources``, in order, image names resolved against their roots."""
    pairs = []
    for source in sources:
        if not source.images_root.is_dir():
            raise ImageError(f"image root {source.images_root} (of {source}) is not a folder")
        for row in read_labelled_pairs(source.pairs):
            root = source.images_root
            pairs.append(TrainingPair(root / row.name1, root / row.name2, row.label, row.source))
    if not pairs:
        raise EvaluationError("no labelled pairs given")
    return pairs


def check_images(pairs: Sequence[TrainingPair], workers: int | None = None) -> int:
    """Decode every distinct image once; raise one ImageError listing all that fail.

    Returns the number of distinct images. Decoding runs in threads (PIL releases the GIL).
    """
    first_use: dict[Path, str] = {}
    for pair in pairs:
        first_use.setdefault(pair.image1, pair.source)
        first_use.setdefault(pair.image2, pair.source)
    images = list(first_use)

    def problem(path: Path) -> str | None:
        try:
            read_rgb(path)
        except ImageError as err:
            return str(err)
        return None

    workers = workers or min(16, os.cpu_count() or 1)
    with ThreadPoolExecutor(workers) as pool:
        problems = [
            (path, message)
            for path, message in zip(images, pool.map(problem, images), strict=True)
            if message is not None
        ]
    if problems:
        shown = [f"  {message} (first used at {first_use[path]})" for path, message in problems]
        more = f"\n  ... and {len(problems) - _SHOWN} more" if len(problems) > _SHOWN else ""
        raise ImageError(
            f"{len(problems)} of {len(images)} training/validation images cannot be read "
            "(fix or drop their pairs; no pair is ever replaced by another):\n"
            + "\n".join(shown[:_SHOWN])
            + more
        )
    return len(images)


def labels_of(pairs: Sequence[TrainingPair]) -> np.ndarray:
    return np.array([pair.label for pair in pairs], dtype=np.int64)


def resize_to(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """The reference 'resize' mode at a (height, width) batch size: the long edge to
    max(height, width), aspect kept, then stretched to exactly width x height (uint8)."""
    h, w = image.shape[:2]
    scale = max(height, width) / max(h, w)
    pre = pil_resize(image, (int(round(w * scale)), int(round(h * scale))))
    return pil_resize(pre, (width, height))


def load_pair(pair: TrainingPair, size: tuple[int, int], flip: bool = False) -> torch.Tensor:
    """(2, 3, H, W) uint8: the pair's two images at ``size``, swapped if ``flip``."""
    images = [resize_to(read_rgb(path), *size) for path in (pair.image1, pair.image2)]
    if flip:
        images.reverse()
    stacked = np.stack(images)  # (2, H, W, 3)
    return torch.from_numpy(np.ascontiguousarray(stacked)).permute(0, 3, 1, 2)


class PlannedBatches(Dataset):
    """Item k is planned batch k, loaded: ``(images (B, 2, 3, H, W) uint8, labels (B,))``.

    All randomness is in the plan, so a DataLoader with any number of workers yields the same
    tensors in the same order.
    """

    def __init__(self, pairs: Sequence[TrainingPair], batches: Sequence[PlannedBatch]):
        self.pairs = pairs
        self.batches = batches

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        batch = self.batches[k]
        images = torch.stack(
            [
                load_pair(self.pairs[i], batch.size, flip)
                for i, flip in zip(batch.indices, batch.flips, strict=True)
            ]
        )
        labels = torch.tensor([self.pairs[i].label for i in batch.indices], dtype=torch.long)
        return images, labels


def validation_batches(num_pairs: int, batch_size: int, resolution: int) -> list[PlannedBatch]:
    """Validation in list order, unflipped, at the scorer's square inference size."""
    batches = []
    for start in range(0, num_pairs, batch_size):
        indices = tuple(range(start, min(start + batch_size, num_pairs)))
        batches.append(PlannedBatch(indices, (resolution, resolution), (False,) * len(indices)))
    return batches
