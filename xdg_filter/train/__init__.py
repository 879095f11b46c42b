"""``xdg-filter train``: the paper's fine-tuning recipe (§3.2) on labelled pairs."""

from xdg_filter.train.data import PairSource, TrainingPair, check_images, read_sources
from xdg_filter.train.loop import train, validate
from xdg_filter.train.recipe import Recipe, focal_loss, learning_rate, plan_epoch, training_sizes
from xdg_filter.train.start import initial_model
from xdg_filter.train.state import TrainingError, TrainingResult, resume_checkpoint

__all__ = [
    "PairSource",
    "Recipe",
    "TrainingError",
    "TrainingPair",
    "TrainingResult",
    "check_images",
    "focal_loss",
    "initial_model",
    "learning_rate",
    "plan_epoch",
    "read_sources",
    "resume_checkpoint",
    "train",
    "training_sizes",
    "validate",
]
