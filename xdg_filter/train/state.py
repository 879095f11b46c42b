"""What a training run keeps on disk and reads back: epoch checkpoints, the best one, and the
training state that ``resume=True`` continues from (see ``loop`` for the folder layout).

The state holds no weights of its own: they are the epoch checkpoint's (0.49 GB for Base), which
the state names. RNG states are saved for every process, since each draws its own dropout masks.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import torch

from xdg_filter.errors import ExitCode, OutputError, XdgFilterError
from xdg_filter.model.weights import load_strict, read_checkpoint
from xdg_filter.train import distributed
from xdg_filter.train.recipe import Recipe

STATE_FILE = "training_state.pt"
BEST_FILE = "best.pth"
# What save_epoch writes (but "format"): a resumed run needs every one.
_STATE_KEYS = {"checkpoint", "optimizer", "scheduler", "rng", "epoch", "step", "best_epoch",
               "best_ap", "recipe", "num_train_pairs", "world_size"}  # fmt: skip
_RESUMABLE_CHANGES = {"epochs"}  # a resumed run may extend training (the reference's --max_epochs)


class TrainingError(XdgFilterError):
    code = ExitCode.USAGE


@dataclass(frozen=True)
class EpochResult:
    epoch: int
    train_loss: float
    checkpoint: Path | None
    validation: dict[str, object] | None = None
    is_best: bool = False


@dataclass
class TrainingResult:
    out_dir: Path
    epochs: list[EpochResult] = field(default_factory=list)
    best_epoch: int | None = None
    best_ap: float | None = None
    resumed_from_epoch: int | None = None

    def to_json(self) -> dict[str, object]:
        return {
            "out_dir": str(self.out_dir),
            "best_epoch": self.best_epoch,
            "best_ap": self.best_ap,
            "best_checkpoint": None if self.best_epoch is None else str(self.out_dir / BEST_FILE),
            "resumed_from_epoch": self.resumed_from_epoch,
            "epochs": [
                {
                    "epoch": e.epoch,
                    "train_loss": e.train_loss,
                    "checkpoint": str(e.checkpoint) if e.checkpoint else None,
                    "validation": e.validation,
                    "best": e.is_best,
                }
                for e in self.epochs
            ],
        }


def save_epoch(
    out_dir, model, optimizer, scheduler, recipe, processes, result,
    epoch, step, train_loss, validation, num_train_pairs,
) -> EpochResult:  # fmt: skip
    rng = distributed.gather(processes, _rng_state(model))
    is_best = validation is not None and (
        result.best_ap is None or validation["ap"] > result.best_ap
    )
    if is_best:
        result.best_epoch, result.best_ap = epoch, float(validation["ap"])
    checkpoint = out_dir / "checkpoints" / f"epoch_{epoch:02d}.pth"
    if processes.is_main:
        weights = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        _atomic_save(weights, checkpoint)
        if is_best:
            with writing(out_dir / BEST_FILE):
                shutil.copyfile(checkpoint, out_dir / f".{BEST_FILE}.tmp")
                os.replace(out_dir / f".{BEST_FILE}.tmp", out_dir / BEST_FILE)
        state = {
            "format": "xdg-filter training state 1",
            # The weights are the epoch checkpoint's (not copied: it is 0.49 GB for Base).
            "checkpoint": checkpoint.name,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "rng": rng,
            "epoch": epoch,
            "step": step,
            "best_epoch": result.best_epoch,
            "best_ap": result.best_ap,
            "recipe": recipe.to_json(),
            "num_train_pairs": num_train_pairs,
            "world_size": processes.world_size,
        }
        _atomic_save(state, out_dir / STATE_FILE)
    distributed.barrier(processes)
    return EpochResult(epoch, train_loss, checkpoint, validation, is_best)


def resume_checkpoint(out_dir: str | Path) -> Path:
    """The epoch checkpoint a ``resume=True`` run in ``out_dir`` continues from."""
    return Path(out_dir) / "checkpoints" / _read_state(Path(out_dir))["checkpoint"]


def _read_state(out_dir: Path) -> dict:
    """The saved state, its recipe as a Recipe; a damaged or hand-edited file is refused."""
    path = out_dir / STATE_FILE
    if not path.is_file():
        raise TrainingError(f"--resume: no {STATE_FILE} in {out_dir}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # garbage, truncated, empty: torch raises a different class for each
        raise _damaged(path, "not a readable torch file") from None
    if not isinstance(state, dict) or not isinstance(state.get("checkpoint"), str):
        raise _damaged(path, "no checkpoint name")
    missing = sorted(_STATE_KEYS - set(state))
    if missing:
        raise _damaged(path, f"no {', '.join(missing)}")
    try:
        state["recipe"] = Recipe(**{k: _tuples(v) for k, v in state["recipe"].items()})
    except (AttributeError, TypeError, ValueError) as err:
        raise _damaged(path, f"its recipe: {err}") from None
    return state


def _damaged(path: Path, reason: str) -> TrainingError:
    return TrainingError(
        f"--resume: {path} is damaged ({reason}); start over with a new --out (add --init "
        f"{path.parent / 'checkpoints'}/epoch_NN.pth to start from its trained weights)"
    )


def restore(out_dir, model, optimizer, scheduler, recipe, processes, result):
    state = _read_state(out_dir)
    saved = state["recipe"]
    changed = [k for k, v in recipe.to_json().items() if saved.to_json()[k] != v]
    refused = sorted(set(changed) - _RESUMABLE_CHANGES)
    if refused:
        raise TrainingError(
            f"--resume: the recipe differs from the saved run in {', '.join(refused)}; "
            "a resumed run must use the same settings (only --epochs may change)"
        )
    if state["world_size"] != processes.world_size:
        raise TrainingError(
            f"--resume: the run used {state['world_size']} process(es), this one "
            f"{processes.world_size}; resume with the same number"
        )
    checkpoint = out_dir / "checkpoints" / state["checkpoint"]
    if not checkpoint.is_file():
        raise TrainingError(
            f"--resume: {checkpoint}, the weights of epoch {state['epoch']}, is gone"
        )
    load_strict(model, read_checkpoint(checkpoint), source=checkpoint)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    _set_rng_state(model, state["rng"][processes.rank])
    result.best_epoch, result.best_ap = state["best_epoch"], state["best_ap"]
    result.resumed_from_epoch = state["epoch"]
    return state


def _rng_state(model) -> dict[str, torch.Tensor]:
    state = {"cpu": torch.get_rng_state()}
    device = next(model.parameters()).device
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(model, state: dict[str, torch.Tensor]) -> None:
    torch.set_rng_state(state["cpu"])
    device = next(model.parameters()).device
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _tuples(value):
    """JSON-ish lists back to the tuples a Recipe holds."""
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


@contextlib.contextmanager
def writing(path: Path):
    """A write into the run folder that fails (disk full, a file where a folder must be) is an
    OutputError (exit 15) saying what stays, not a traceback in the middle of training."""
    try:
        yield
    except (OSError, RuntimeError) as err:  # torch.save says RuntimeError for a failed write
        raise OutputError(
            f"cannot write {path} ({err}); the epochs saved before it stay, and --resume "
            "continues from the last one once there is room"
        ) from None


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with writing(path):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(obj, tmp)
            os.replace(tmp, path)
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)  # a partial file of half a gigabyte
