"""Builders for the model tests: small models with every weight random (not just initialised)."""

from __future__ import annotations

import torch

from xdg_filter.model.random_weights import randomise_
from xdg_filter.model.xdg import XDGClassifier, XDGConfig

__all__ = ["RESOLUTION", "randomise_", "random_xdg"]

RESOLUTION = 112  # 8 x 8 patches: fast on CPU, still exercises pos-embed interpolation


def random_xdg(seed: int = 0) -> XDGClassifier:
    """Small XDG, every weight random; ``predict`` in fp32, the numerical reference (``auto``
    would be bf16 on a CPU with AMX or AVX512-BF16)."""
    torch.manual_seed(seed)
    model = randomise_(XDGClassifier(XDGConfig(backbone="small")), seed).eval()
    model.inference_dtype = "fp32"
    return model
