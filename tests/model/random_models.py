"""Builders for the model tests: small models with every weight random (not just initialised)."""

from __future__ import annotations

import torch

from xdg_filter.model.random_weights import randomise_
from xdg_filter.model.xdg import XDGClassifier, XDGConfig

__all__ = ["RESOLUTION", "randomise_", "random_xdg"]

RESOLUTION = 112  # 8 x 8 patches: fast on CPU, still exercises pos-embed interpolation


def random_xdg(seed: int = 0) -> XDGClassifier:
    torch.manual_seed(seed)
    return randomise_(XDGClassifier(XDGConfig(backbone="small")), seed).eval()
