"""The model a training run starts from: DA3 hub weights (paper §3.2) or an XDG checkpoint."""

from __future__ import annotations

from pathlib import Path

import torch

from xdg_filter.errors import WeightsError
from xdg_filter.model.weights import DA3_MARKER, infer_backbone, load_strict, read_checkpoint
from xdg_filter.model.xdg import XDGClassifier, XDGConfig

TRAINED_PARTS = ("LoRA adapters", "camera token", "fusion MLP", "head")


def initial_model(init: str | Path | None, backbone: str | None = None, seed: int = 42):
    """(model, description) for ``--init``.

    - an official DA3 hub checkpoint (``model.backbone.pretrained.*``): DA3 weights loaded
      strictly, LoRA (r 8, alpha 16, dropout 0.05 on qkv/proj/fc1/fc2) zero-effect, fusion MLP
      and head fresh -- the paper's starting point;
    - an XDG checkpoint (official ``xdg.pth`` or one this command wrote): loaded strictly, to
      continue or fine-tune;
    - None: every weight random (only useful for smoke tests).

    ``backbone`` (small/base/large) must agree with the checkpoint when both are given. The fresh
    parts are initialised from ``seed``, so two runs with one seed start from one model.
    """
    torch.manual_seed(seed)
    if init is None:
        model = XDGClassifier(XDGConfig(backbone=backbone or "base"))
        return model, f"RANDOM DA3-{model.config.backbone} weights (no --init: a smoke test only)"
    state_dict = read_checkpoint(init)
    found = infer_backbone(state_dict, init)
    if backbone is not None and backbone != found:
        raise WeightsError(f"--backbone {backbone}, but {init} holds a DA3-{found} backbone")
    config = XDGConfig(backbone=found)
    is_da3 = any(DA3_MARKER in k for k in state_dict) and not any(".lora_" in k for k in state_dict)
    if is_da3:
        return XDGClassifier.from_da3_checkpoint(init, config), f"DA3-{found} hub weights {init}"
    model = XDGClassifier(config)
    load_strict(model, state_dict, source=init)
    return model, f"XDG checkpoint {init} (DA3-{found})"


def trainable_groups(model: XDGClassifier) -> tuple[list, list]:
    """(head parameters, backbone parameters) that train; everything else stays frozen.

    XDGClassifier freezes DA3 but its LoRA adapters and camera token; the fusion MLP and the
    head train in full. The reference gives the two groups separate lrs (both 1e-4).
    """
    head = [p for p in model.raw_agg_mlp.parameters()] + list(model.classifier.parameters())
    head_ids = {id(p) for p in head}
    backbone = [p for p in model.parameters() if p.requires_grad and id(p) not in head_ids]
    return [p for p in head if p.requires_grad], backbone
