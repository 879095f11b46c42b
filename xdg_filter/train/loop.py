"""The training loop: the recipe applied to labelled pairs, with checkpoints, resume and logs.

What lands in ``out_dir``:

- ``checkpoints/epoch_NN.pth`` after every epoch (0-based, as the recipe counts): the model's
  plain state dict, the official ``xdg.pth`` layout, so ``--weights`` and
  ``XDGClassifier.from_checkpoint`` load it strictly;
- ``best.pth``: the epoch with the highest validation AP so far (a copy of one epoch file);
- ``training_state.pt``: AdamW, scheduler, RNG states of every process, epoch and step, best
  AP, the recipe, and the name of the epoch checkpoint holding the weights -- what
  ``resume=True`` continues from, bit-identically (the batch plan is a function of seed and
  epoch, so only the RNG that drives dropout needs restoring);
- ``log.jsonl``: one JSON object per line (``start``, ``step``, ``epoch``, ``done`` events).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

from xdg_filter.defaults import DEFAULT_THRESHOLD
from xdg_filter.evaluate import evaluate_pairs
from xdg_filter.model.xdg import MATCH_CLASS, XDGClassifier, resolve_device
from xdg_filter.train import distributed
from xdg_filter.train.data import PlannedBatches, TrainingPair, labels_of, validation_batches
from xdg_filter.train.recipe import (
    Recipe,
    focal_loss,
    make_scheduler,
    plan_epoch,
    steps_per_epoch,
)
from xdg_filter.train.start import trainable_groups
from xdg_filter.train.state import (
    STATE_FILE,
    TrainingError,
    TrainingResult,
    restore,
    save_epoch,
    writing,
)

LOG_FILE = "log.jsonl"

VALIDATION_TAU = DEFAULT_THRESHOLD  # only for the logged confusion counts


def check_validation_labels(pairs: Sequence[TrainingPair]) -> None:
    """AP and ROC AUC need both labels: refuse before training rather than after epoch 0."""
    labels = set(labels_of(pairs).tolist())
    if labels != {0, 1}:
        raise TrainingError(
            "validation pairs need both labels, 1 (same surface) and 0 (doppelganger); "
            f"these only have {sorted(labels)}"
        )


def train(
    model: XDGClassifier,
    train_pairs: Sequence[TrainingPair],
    out_dir: str | Path,
    recipe: Recipe | None = None,
    val_pairs: Sequence[TrainingPair] | None = None,
    *,
    device: str | torch.device = "auto",
    resume: bool = False,
    workers: int = 0,
    progress: bool = True,
) -> TrainingResult:
    """Fine-tune ``model`` on ``train_pairs`` by ``recipe`` (default: the paper's), in place.

    Images must already be checked (``data.check_images``). Under torchrun (WORLD_SIZE > 1)
    every process calls this with the same arguments; only rank 0 writes.
    """
    recipe = recipe or Recipe()
    out_dir = Path(out_dir)
    if val_pairs:
        check_validation_labels(val_pairs)
    processes = distributed.from_environment()
    device = distributed.setup(processes, resolve_device(device))
    model.to(device)
    head, backbone = trainable_groups(model)
    optimizer = torch.optim.AdamW(
        [
            {"params": head, "lr": recipe.lr},
            {"params": backbone, "lr": recipe.backbone_lr or recipe.lr},
        ],
        betas=recipe.betas,
        weight_decay=recipe.weight_decay,
    )
    per_epoch = steps_per_epoch(len(train_pairs), recipe, processes.world_size)
    if per_epoch == 0:
        raise TrainingError(f"{len(train_pairs)} training pairs make no batch")
    scheduler = make_scheduler(optimizer, per_epoch, recipe)
    result = TrainingResult(out_dir)
    torch.manual_seed(recipe.seed + processes.rank)  # dropout masks differ between processes
    first_epoch, step = 0, 0
    if resume:
        state = restore(out_dir, model, optimizer, scheduler, recipe, processes, result)
        if len(train_pairs) != state["num_train_pairs"]:
            raise TrainingError(
                f"{out_dir / STATE_FILE} was trained on {state['num_train_pairs']} pairs, "
                f"these are {len(train_pairs)}: resume needs the same training pairs"
            )
        first_epoch, step = state["epoch"] + 1, state["step"]
    elif processes.is_main and (out_dir / STATE_FILE).exists():
        raise TrainingError(f"{out_dir} already holds a training run: pass --resume or a new --out")
    ddp = _wrap(model, processes, device)
    log = _Log(out_dir / LOG_FILE if processes.is_main else None)
    log.write(
        event="start",
        recipe=recipe.to_json(),
        train_pairs=len(train_pairs),
        val_pairs=len(val_pairs or ()),
        steps_per_epoch=per_epoch,
        world_size=processes.world_size,
        device=str(device),
        resumed_from_epoch=result.resumed_from_epoch,
    )
    amp = torch.bfloat16 if device.type == "cuda" and torch.cuda.is_bf16_supported() else None
    for epoch in range(first_epoch, recipe.epochs):
        plan = [
            b.shard(processes.rank, processes.world_size)
            for b in plan_epoch(len(train_pairs), recipe, epoch, processes.world_size)
        ]
        loader = _loader(PlannedBatches(train_pairs, plan), workers, device, recipe.seed, epoch)
        bar = tqdm(
            loader,
            desc=f"epoch {epoch}/{recipe.epochs - 1}",
            # None: shown on a terminal only, so logs of batch jobs are not flooded.
            disable=None if (progress and processes.is_main) else True,
            dynamic_ncols=True,
        )
        model.train()
        losses = []
        for images, labels in bar:
            lr = optimizer.param_groups[0]["lr"]
            loss, grad_norm = _step(ddp, optimizer, images, labels, device, amp, recipe)
            scheduler.step()
            loss = distributed.mean(processes, loss)
            losses.append(loss)
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}")
            log.write(
                event="step",
                epoch=epoch,
                step=step,
                loss=loss,
                lr=lr,
                grad_norm=grad_norm,
                size=list(images.shape[-2:]),
            )
            step += 1
        validation = None
        if val_pairs:
            validation = validate(model, val_pairs, recipe, device, processes, workers, amp)
        epoch_result = save_epoch(
            out_dir, model, optimizer, scheduler, recipe, processes, result,
            epoch, step, float(np.mean(losses)), validation, len(train_pairs),
        )  # fmt: skip
        result.epochs.append(epoch_result)
        log.write(
            event="epoch",
            epoch=epoch,
            train_loss=epoch_result.train_loss,
            validation=validation,
            checkpoint=str(epoch_result.checkpoint) if epoch_result.checkpoint else None,
            best=epoch_result.is_best,
        )
    log.write(event="done", best_epoch=result.best_epoch, best_ap=result.best_ap)
    distributed.teardown(processes)
    return result


def _wrap(model, processes, device):
    if not processes.distributed:
        return model
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)


def _loader(dataset, workers: int, device, seed: int, epoch: int) -> DataLoader:
    # batch_size=None: items are whole planned batches. A private generator keeps the
    # DataLoader from drawing on the global RNG that drives dropout.
    return DataLoader(
        dataset,
        batch_size=None,
        shuffle=False,
        num_workers=workers,
        pin_memory=device.type == "cuda",
        generator=torch.Generator().manual_seed(seed * 1000 + epoch),
    )


def _step(ddp, optimizer, images, labels, device, amp, recipe: Recipe) -> tuple[float, float]:
    """One optimizer step; returns (loss, gradient norm before clipping)."""
    images = images.to(device, non_blocking=True).float() / 255
    labels = labels.to(device, non_blocking=True)
    optimizer.zero_grad(set_to_none=True)
    with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
        logits = ddp(images)
    loss = focal_loss(logits, labels, recipe.focal_gamma)
    loss.backward()
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    max_norm = recipe.grad_clip if recipe.grad_clip > 0 else math.inf
    grad_norm = torch.nn.utils.clip_grad_norm_(parameters, max_norm)
    optimizer.step()
    return float(loss.detach()), float(grad_norm)


@torch.no_grad()
def validate(model, pairs, recipe: Recipe, device, processes, workers=0, amp=None) -> dict:
    """AP, ROC AUC, P@R=0.85, R@P=0.99 (and the focal loss) at the square inference size.

    Under DDP each process scores every N-th batch and rank 0 assembles the scores by pair
    index, never by arrival order.
    """
    model.eval()
    batches = validation_batches(len(pairs), recipe.batch_size, recipe.resolution)
    mine = batches[processes.rank :: processes.world_size]
    loader = _loader(PlannedBatches(pairs, mine), workers, device, recipe.seed, -1)
    scored: list[tuple[int, float, float]] = []  # (pair index, p_match, loss)
    for batch, (images, labels) in zip(mine, loader, strict=True):
        images = images.to(device).float() / 255
        with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
            logits = model(images).float()
        focal = focal_loss(logits, labels.to(device), recipe.focal_gamma, "none").cpu().tolist()
        p_match = logits.softmax(dim=-1)[:, MATCH_CLASS].cpu().tolist()
        scored += list(zip(batch.indices, p_match, focal, strict=True))
    scored = sorted(s for part in distributed.gather(processes, scored) for s in part)
    model.train()
    p_match = np.array([s[1] for s in scored])
    evaluation = evaluate_pairs(labels_of(pairs), p_match, VALIDATION_TAU).to_json()
    evaluation.pop("ms_per_pair")
    evaluation["loss"] = float(np.mean([s[2] for s in scored]))
    return evaluation


class _Log:
    """Append-only JSON lines; a no-op on ranks other than 0."""

    def __init__(self, path: Path | None):
        self.path = path
        if path is not None:
            with writing(path):
                path.parent.mkdir(parents=True, exist_ok=True)

    def write(self, **record) -> None:
        if self.path is None:
            return
        record = {"time": round(time.time(), 3), **record}
        with writing(self.path), self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
