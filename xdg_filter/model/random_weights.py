"""Random weights for tests and benchmarks: every parameter drawn, not just initialised.

Never used for scoring: a model with these weights answers at random. It exists so that the
tests and ``benchmarks/bench_xdg.py`` exercise every weight (no all-zero LoRA B, no all-one
norm) without the published checkpoint.
"""

from __future__ import annotations

import torch
from torch import nn


def randomise_(module: nn.Module, seed: int = 0) -> nn.Module:
    """Give every parameter a random value, so no test passes by an all-zero or all-one tensor.

    Norm weights and LayerScale gammas stay near 1 and matrices small, so activations stay sane
    through 12 blocks; LoRA B matrices become non-zero, so the adapters have an effect.
    """
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, parameter in module.named_parameters():
            noise = torch.randn(parameter.shape, generator=generator)
            if name.endswith("gamma") or ("norm" in name and name.endswith("weight")):
                parameter.copy_(1 + 0.2 * noise)
            elif name.endswith(("cls_token", "camera_token", "pos_embed")):
                parameter.copy_(noise)
            else:
                parameter.copy_(0.02 * noise)
    return module
