"""``xdg-filter train``: fine-tune XDG on labelled pairs by the paper's recipe (§3.2)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import click

from xdg_filter.cli_common import fail
from xdg_filter.cli_options import (
    FiniteFloatRange,
    device_option,
    json_option,
    resolution_option,
)
from xdg_filter.engine.batching import GIB, free_memory_bytes
from xdg_filter.errors import UsageError, XdgFilterError
from xdg_filter.model.xdg import resolve_device
from xdg_filter.train import (
    PairSource,
    Recipe,
    check_images,
    initial_model,
    read_sources,
)
from xdg_filter.train import train as run_training
from xdg_filter.train.distributed import from_environment
from xdg_filter.train.state import resume_checkpoint

TRAIN_HELP = """Fine-tune XDG on labelled pairs by the paper's recipe (§3.2).

\b
  xdg-filter train --init da3-base/model.safetensors --train images/:train.txt \\
      --val images/:val.npy --out runs/mine
  xdg-filter train --out runs/mine --resume --train ... --val ...      continue
  torchrun --nproc_per_node 4 -m xdg_filter train ...                  4 GPUs (DDP)

A pair list holds `image1 image2 label` lines (label 1 = same surface, 0 = doppelganger) or is
a Doppelgangers/XDG .npy list ([img0, img1, label, ...] rows); image names are relative to its
ROOT. Every image is decoded before training and all unreadable ones are reported at once.

Recipe defaults: focal loss gamma 1; AdamW lr 1e-4, betas (0.9, 0.999), weight decay 0.05; 10
epochs; linear warm-up over the first epoch; x0.8 per epoch from epoch 3 (0-based), floor 1e-8;
gradient clipping at 1.0; input order flipped with p 0.5; batches at 560x560, 560x420, 560x364,
560x322 and transposes (--resolution scales them); bf16 autocast on CUDA.

OUT receives checkpoints/epoch_NN.pth (the xdg.pth layout: pass it to --weights), best.pth
(highest validation AP), training_state.pt (for --resume) and log.jsonl.
"""


def _sources(specs, roots, lists, what: str) -> list[PairSource]:
    if len(roots) != len(lists):
        raise click.UsageError(f"--{what}-images-root and --{what}-pairs must come in pairs")
    sources = []
    for spec in specs:
        try:
            sources.append(PairSource.parse(spec))
        except XdgFilterError as err:
            raise click.UsageError(f"--{what} {spec!r}: expected ROOT:LIST") from err
    return sources + [PairSource(Path(r), Path(p)) for r, p in zip(roots, lists, strict=True)]


def _check_out_dir(out_dir: Path) -> None:
    """Refuse an --out where no run folder can be made, before the images are read and the
    model is built: create (and remove) a folder in the nearest existing folder on the way."""
    existing = out_dir.absolute()
    try:
        while not existing.exists():
            existing = existing.parent
        os.rmdir(tempfile.mkdtemp(dir=existing))  # a file, /dev/null: NotADirectoryError
    except OSError as err:
        raise UsageError(
            f"--out {out_dir}: cannot create the run folder ({existing}: {err.strerror})"
        ) from None


# Peak memory of one training pair per step on the CPU at 560 px, fp32 (measured in session 13:
# the peak RSS of a one-step run with 1 and 2 pairs a batch, minus the model before training).
# Large is not measured: scaled from Base by its blocks and width (24 x 1024 against 12 x 768).
CPU_GIB_PER_PAIR_AT_560 = {"small": 4.3, "base": 8.8, "large": 8.8 * 2 * 1024 / 768}


def cpu_memory_warning(backbone: str, recipe: Recipe, available: int) -> str | None:
    """A warning when a CPU step of ``recipe`` would need more than ``available`` bytes: the
    defaults (16 pairs at 560 px) need about 140 GiB with Base, and the kernel's out-of-memory
    killer ended such a run (on a 24 GiB machine) without a word."""
    per_pair = CPU_GIB_PER_PAIR_AT_560[backbone] * (recipe.resolution / 560) ** 2 * GIB
    needed = per_pair * recipe.batch_size
    if needed <= available:
        return None
    fits = int(available // per_pair)
    advice = f"--batch-size {fits}" if fits >= 1 else "a lower --resolution"
    return (
        f"xdg-filter: warning: training DA3-{backbone.capitalize()} on the CPU at "
        f"{recipe.resolution} px needs about {needed / GIB:.0f} GiB a step for "
        f"{recipe.batch_size} pairs ({per_pair / GIB:.1f} GiB each, measured), and "
        f"{available / GIB:.0f} GiB is available: the system may kill it; try {advice}"
    )


@click.command("train", help=TRAIN_HELP, context_settings={"max_content_width": 100})
@click.option(
    "--train",
    "train_specs",
    multiple=True,
    metavar="ROOT:LIST",
    help="Training pairs: image root and pair list (repeatable).",
)
@click.option(
    "--images-root",
    "train_roots",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Image root of the next --pairs (repeatable; an alternative to --train).",
)
@click.option(
    "--pairs",
    "train_lists",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Pair list under the matching --images-root.",
)
@click.option(
    "--val",
    "val_specs",
    multiple=True,
    metavar="ROOT:LIST",
    help="Validation pairs (repeatable); needs both labels.",
)
@click.option(
    "--val-images-root",
    "val_roots",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Image root of the next --val-pairs.",
)
@click.option(
    "--val-pairs",
    "val_lists",
    multiple=True,
    type=click.Path(path_type=Path),
    help="Validation pair list under the matching --val-images-root.",
)
@click.option(
    "--init",
    type=click.Path(path_type=Path),
    help="Start from an official DA3 hub checkpoint (LoRA and head fresh) or an XDG checkpoint.",
)
@click.option(
    "--backbone",
    type=click.Choice(["small", "base", "large"]),
    help="DA3 size; read off --init when given.",
)
@click.option("--epochs", type=click.IntRange(1), default=Recipe.epochs, show_default=True)
@click.option(
    "--lr",
    type=FiniteFloatRange(0, min_open=True),
    default=Recipe.lr,
    show_default=True,
)
@click.option(
    "--batch-size",
    type=click.IntRange(1),
    default=Recipe.batch_size,
    show_default=True,
    help="Pairs per step per process.",
)
@resolution_option(
    default=Recipe.resolution,
    help="Scales the batch sizes (560 = the paper's); also the square validation size.",
)
@click.option(
    "--out", "out_dir", required=True, type=click.Path(path_type=Path), help="Run folder."
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue the run in --out after its last epoch (same pairs, recipe; --epochs may grow).",
)
@device_option()
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=Recipe.seed, show_default=True)
@click.option(
    "--workers",
    type=click.IntRange(0, 64),
    default=min(4, os.cpu_count() or 1),
    show_default="min(4, CPU cores)",
    help="Image-loading processes.",
)
@json_option(help="Print the run summary as one JSON object on stdout.")
def train(
    train_specs, train_roots, train_lists, val_specs, val_roots, val_lists, init, backbone,
    epochs, lr, batch_size, resolution, out_dir, resume, device, seed, workers, as_json,
) -> None:  # fmt: skip
    train_sources = _sources(train_specs, train_roots, train_lists, "train")
    if not train_sources:
        raise click.UsageError("give training pairs: --train ROOT:LIST (or --images-root/--pairs)")
    val_sources = _sources(val_specs, val_roots, val_lists, "val")
    main_process = from_environment().is_main
    try:
        recipe = Recipe(
            epochs=epochs, lr=lr, batch_size=batch_size, resolution=resolution, seed=seed
        )
        where = resolve_device(device)  # a device that cannot work fails before the images
    except ValueError as err:
        raise click.UsageError(str(err)) from err
    try:
        _check_out_dir(out_dir)
        start_from = resume_checkpoint(out_dir) if resume else init  # a damaged state fails here
        train_pairs = read_sources(train_sources)
        val_pairs = read_sources(val_sources) if val_sources else []
        images = check_images([*train_pairs, *val_pairs])
        model, start = initial_model(start_from, backbone, seed)
        if main_process and where.type == "cpu":
            warning = cpu_memory_warning(model.config.backbone, recipe, free_memory_bytes(where))
            if warning:
                click.echo(warning, err=True)
        if main_process:
            click.echo(
                f"xdg-filter: {len(train_pairs)} training and {len(val_pairs)} validation "
                f"pairs, {images} images; starting from "
                + ("the run in " + str(out_dir) if resume else start),
                err=True,
            )
        result = run_training(
            model, train_pairs, out_dir, recipe, val_pairs,
            device=device, resume=resume, workers=workers,
        )  # fmt: skip
    except XdgFilterError as err:
        fail(err)
    if not main_process:
        return
    if as_json:
        click.echo(json.dumps(result.to_json(), indent=2))
    best = "no validation pairs" if result.best_epoch is None else (
        f"best epoch {result.best_epoch} (AP {result.best_ap:.4f}): {out_dir / 'best.pth'}"
    )  # fmt: skip
    click.echo(f"xdg-filter: trained to epoch {recipe.epochs - 1}; {best}", err=True)
