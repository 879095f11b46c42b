"""The XDG classifier in pure torch: DA3 backbone + LoRA + camera-token head, and its weights.

Knows nothing of COLMAP: images in, p(match) out. Finding the weights on disk is
:mod:`xdg_filter.weights`.
"""

from xdg_filter.model.da3 import DA3_CONFIGS, DA3Backbone, DA3Config
from xdg_filter.model.lora import LoRALinear, inject_lora, merge_lora
from xdg_filter.model.precision import autocast_dtype, resolve_dtype
from xdg_filter.model.preprocess import DEFAULT_RESOLUTION, check_resolution, load_image
from xdg_filter.model.weights import read_checkpoint
from xdg_filter.model.xdg import XDGClassifier, XDGConfig, resolve_device

__all__ = [
    "DA3_CONFIGS",
    "DEFAULT_RESOLUTION",
    "DA3Backbone",
    "DA3Config",
    "LoRALinear",
    "XDGClassifier",
    "XDGConfig",
    "autocast_dtype",
    "check_resolution",
    "inject_lora",
    "load_image",
    "merge_lora",
    "read_checkpoint",
    "resolve_device",
    "resolve_dtype",
]
