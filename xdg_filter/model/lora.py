"""Low-rank adaptation (LoRA) of frozen linear layers, as XDG fine-tunes DA3.

``y = W x + b + (alpha / r) * B A dropout(x)`` with ``A`` (r x in) Kaiming-uniform and ``B``
(out x r) zero-initialised, so a freshly injected adapter leaves the network unchanged. The
wrapped layer keeps its parameters under ``.linear`` and the adapter under ``.lora_a`` /
``.lora_b`` -- the key names of the official XDG checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor, nn

# XDG adapts attention (qkv, proj) and MLP (fc1, fc2) linears of every block.
DEFAULT_TARGETS = ("qkv", "proj", "fc1", "fc2")


class LoRALinear(nn.Module):
    def __init__(self, linear: nn.Linear, rank: int = 8, alpha: float = 16.0, dropout=0.05):
        super().__init__()
        self.linear = linear
        self.rank = rank
        self.scaling = alpha / rank
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.lora_a = nn.Linear(linear.in_features, rank, bias=False)
        self.lora_b = nn.Linear(rank, linear.out_features, bias=False)
        nn.init.kaiming_uniform_(self.lora_a.weight, a=math.sqrt(5))
        nn.init.zeros_(self.lora_b.weight)
        for parameter in self.linear.parameters():
            parameter.requires_grad_(False)

    @property
    def in_features(self) -> int:
        return self.linear.in_features

    @property
    def out_features(self) -> int:
        return self.linear.out_features

    def forward(self, x: Tensor) -> Tensor:
        """x (..., in) -> (..., out)."""
        return self.linear(x) + self.lora_b(self.lora_a(self.dropout(x))) * self.scaling

    def merged(self) -> nn.Linear:
        """A plain Linear computing the same function (in eval mode), with W + s * B A folded in."""
        merged = nn.Linear(
            self.in_features,
            self.out_features,
            bias=self.linear.bias is not None,
            device=self.linear.weight.device,
            dtype=self.linear.weight.dtype,
        )
        with torch.no_grad():
            delta = self.lora_b.weight.float() @ self.lora_a.weight.float()
            weight = self.linear.weight.float() + self.scaling * delta
            merged.weight.copy_(weight.to(merged.weight.dtype))
            if self.linear.bias is not None:
                merged.bias.copy_(self.linear.bias)
        return merged


def inject_lora(
    module: nn.Module,
    targets: Iterable[str] = DEFAULT_TARGETS,
    rank: int = 8,
    alpha: float = 16.0,
    dropout: float = 0.05,
) -> int:
    """Wrap, in place, every nn.Linear whose attribute name is in ``targets``; returns the count.

    Only nn.Linear is wrapped: DA3's ``patch_embed.proj`` is a Conv2d and stays as it is.
    """
    targets = set(targets)
    count = 0
    for parent in list(module.modules()):
        if isinstance(parent, LoRALinear):
            continue
        for name, child in list(parent.named_children()):
            if name in targets and type(child) is nn.Linear:
                setattr(parent, name, LoRALinear(child, rank, alpha, dropout))
                count += 1
    return count


def merge_lora(module: nn.Module) -> int:
    """Replace, in place, every LoRALinear by its merged nn.Linear; returns the count.

    For inference only: it removes the 2 extra low-rank matmuls per layer, and the state dict
    afterwards no longer has the official checkpoint's ``.linear`` / ``.lora_*`` key layout.
    """
    count = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, LoRALinear):
                setattr(parent, name, child.merged())
                count += 1
    return count
