"""The paper's fine-tuning recipe (§3.2), as numbers and pure functions.

Everything that decides *what* is trained on *when* lives here: the focal loss, the learning-rate
schedule, and the per-epoch batch plan (which pairs, in which order, at which resolution, with
which image order). The plan is a pure function of (seed, epoch), so a resumed run replays exactly
the batches a straight run would have seen.

Defaults follow the released training config (``configs/training_configs/training.yaml`` of
xtcpete/xdg; see ``shared/notes/xdg-reference-code.md`` §3); each is a field of ``Recipe`` that a
caller overrides by keyword.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from xdg_filter.defaults import DEFAULT_RESOLUTION

PATCH_SIZE = 14
REFERENCE_RESOLUTION = DEFAULT_RESOLUTION  # the size the recipe's resolution list is for
# (width, height), as the reference's MultiResolutionBatchSampler lists them (§3.2 "multi-
# resolution batches"); the transposes are added by ``training_sizes``.
REFERENCE_SIZES = ((560, 560), (560, 420), (560, 364), (560, 322))


@dataclass(frozen=True)
class Recipe:
    epochs: int = 10
    batch_size: int = 16  # pairs per step and per process (Lightning's per-GPU batch)
    lr: float = 1e-4  # fusion MLP + head
    backbone_lr: float | None = None  # LoRA + camera token; None: same as lr (both 1e-4)
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.05  # on every trainable tensor, norms and camera token included
    warmup_epochs: float = 1.0  # linear warm-up, per step
    decay_start_epoch: int = 3  # 0-based: epochs 0-2 at full lr, epoch 3 at x0.8, ...
    decay_gamma: float = 0.8
    min_lr: float = 1e-8
    grad_clip: float = 1.0  # max total gradient norm; 0 disables clipping
    focal_gamma: float = 1.0
    flip_prob: float = 0.5  # p of swapping (image1, image2), per pair
    sizes: tuple[tuple[int, int], ...] = REFERENCE_SIZES  # (width, height) at 560
    transposes: bool = True
    resolution: int = REFERENCE_RESOLUTION  # scales ``sizes``; also the validation size
    seed: int = 42

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError("epochs and batch_size must be at least 1")
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], not {self.flip_prob}")
        if self.resolution <= 0 or self.resolution % PATCH_SIZE:
            raise ValueError(f"resolution {self.resolution} is not a multiple of {PATCH_SIZE}")

    def to_json(self) -> dict[str, object]:
        return asdict(self)


def training_sizes(recipe: Recipe) -> list[tuple[int, int]]:
    """The candidate batch sizes as (height, width), uniform per batch.

    At the reference resolution: 560x560, 560x420, 560x364, 560x322 (W x H) and the three
    non-square transposes -- 7 candidates, as the reference sampler draws from. At another
    ``resolution`` every side is scaled and rounded to the nearest patch multiple (ties to even,
    >= 1 patch); coinciding sizes stay separate entries, so the draw keeps the reference's
    proportions.
    """
    scale = recipe.resolution / REFERENCE_RESOLUTION

    def side(pixels: int) -> int:
        return max(1, round(pixels * scale / PATCH_SIZE)) * PATCH_SIZE

    sizes = [(side(h), side(w)) for w, h in recipe.sizes]
    if recipe.transposes:
        sizes += [(w, h) for h, w in sizes if h != w]
    return sizes


# --- loss ------------------------------------------------------------------------------------


def focal_loss(logits: Tensor, labels: Tensor, gamma: float = 1.0, reduction="mean") -> Tensor:
    """Focal loss (Lin et al. 2017) on 2-class logits: (1 - p_t)^gamma * CE, no alpha weighting.

    logits (B, 2), labels (B,) in {0, 1} -> the mean (or, with reduction "none", (B,)); computed
    in fp32 whatever the autocast dtype.
    """
    ce = F.cross_entropy(logits.float(), labels.long(), reduction="none")
    p_true = torch.exp(-ce)
    loss = (1.0 - p_true) ** gamma * ce
    return loss.mean() if reduction == "mean" else loss


# --- learning-rate schedule ----------------------------------------------------------------


def lr_factor(step: int, steps_per_epoch: int, recipe: Recipe) -> float:
    """The multiplier of the base lr at optimizer step ``step`` (0-based, global).

    - warm-up: ``(step + 1) / warmup_steps`` during the first ``warmup_epochs`` (the first step
      is not wasted at lr 0);
    - step decay: ``gamma ** (epoch - decay_start_epoch + 1)`` from epoch ``decay_start_epoch``
      on (0-based), so 10 epochs end at 0.8^7 = 0.21x, as the reference's final epoch;
    - the floor ``min_lr`` is applied by ``learning_rate``.
    """
    epoch = step // steps_per_epoch
    factor = 1.0
    warmup_steps = round(recipe.warmup_epochs * steps_per_epoch)
    if step < warmup_steps:
        factor = (step + 1) / warmup_steps
    if epoch >= recipe.decay_start_epoch:
        factor *= recipe.decay_gamma ** (epoch - recipe.decay_start_epoch + 1)
    return factor


def learning_rate(base_lr: float, step: int, steps_per_epoch: int, recipe: Recipe) -> float:
    """The lr of a parameter group with ``base_lr`` at ``step``, floored at ``min_lr``."""
    return max(recipe.min_lr, base_lr * lr_factor(step, steps_per_epoch, recipe))


def make_scheduler(optimizer, steps_per_epoch: int, recipe: Recipe):
    """A per-step LambdaLR following ``learning_rate`` for each group's initial lr.

    The lambdas are plain closures, so the scheduler's state dict holds only numbers (a resumed
    run rebuilds them from the recipe).
    """

    def schedule(base_lr: float):
        def factor(step: int) -> float:
            return learning_rate(base_lr, step, steps_per_epoch, recipe) / base_lr

        return factor

    lambdas = [schedule(group["lr"]) for group in optimizer.param_groups]
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambdas)


# --- the batch plan ------------------------------------------------------------------------


@dataclass(frozen=True)
class PlannedBatch:
    """One optimizer step: pair indices, the (height, width) every image is resized to, and
    per pair whether its two images are swapped."""

    indices: tuple[int, ...]
    size: tuple[int, int]
    flips: tuple[bool, ...] = ()

    def shard(self, rank: int, world_size: int) -> PlannedBatch:
        """This process's share under DDP: every world_size-th pair."""
        return PlannedBatch(self.indices[rank::world_size], self.size, self.flips[rank::world_size])


def plan_epoch(
    num_pairs: int, recipe: Recipe, epoch: int, world_size: int = 1
) -> list[PlannedBatch]:
    """The batches of one epoch, a pure function of (recipe.seed, epoch).

    Pairs are shuffled; each global batch holds ``batch_size x world_size`` pairs (the last may
    be smaller; under DDP one with fewer pairs than processes is dropped, so no process idles);
    its size is drawn uniformly from ``training_sizes``; each pair is flipped with
    ``flip_prob``.
    """
    rng = np.random.default_rng([recipe.seed, epoch])
    order = rng.permutation(num_pairs)
    sizes = training_sizes(recipe)
    per_step = recipe.batch_size * world_size
    batches = []
    for start in range(0, num_pairs, per_step):
        indices = order[start : start + per_step]
        if len(indices) < world_size:
            break
        size = sizes[int(rng.integers(len(sizes)))]
        flips = rng.random(len(indices)) < recipe.flip_prob
        batches.append(
            PlannedBatch(tuple(int(i) for i in indices), size, tuple(bool(f) for f in flips))
        )
    return batches


def steps_per_epoch(num_pairs: int, recipe: Recipe, world_size: int = 1) -> int:
    """len(plan_epoch(...)) without drawing the plan."""
    full, rest = divmod(num_pairs, recipe.batch_size * world_size)
    return full + (rest >= world_size and rest > 0)
