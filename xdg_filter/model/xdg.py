"""XDG: a doppelganger classifier on DA3 camera tokens.

Method, as the released model computes it (xtcpete/xdg ``src/models/vit_classifier.py``):

1. A pair of images (A, B), each ImageNet-normalised, is run through the DA3 backbone (with LoRA
   r = 8, alpha = 16 on every qkv, proj, fc1 and fc2) in **both orders**, [A, B] and [B, A], as
   one batch of 2B two-view groups: DA3 is not order-invariant (view 0 gets the reference
   camera token).
2. At each global stage s in {5, 7, 9, 11} the backbone yields a camera token per view,
   c_s of shape (2B, 2, C_e), C_e = 2 x 768 (last local block's token ++ the global block's).
3. The reversed pass is realigned to the canonical view order, flip(c_s[B:], views), and fused
   with the forward pass by one MLP shared by all stages:
   f_s = MLP([c_s[:B] ; flip(c_s[B:])]), 2 C_e -> 4 C_e -> C_e with GELU.
4. Each stage is projected, t_s = LayerNorm(Linear_s(f_s)), C_e -> 768.
5. The 4 stages x 2 views = 8 tokens are mean-pooled and classified by
   LayerNorm -> Linear -> GELU -> Dropout(0.1) -> Linear(768 -> 2); p(match) = softmax(z)[1].

The fusion is not exactly symmetric in A and B (swapping them swaps the concatenation halves);
the reference relies on training with random order flips for robustness, and so do we.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from xdg_filter.model.da3 import DA3_CONFIGS, DA3Backbone
from xdg_filter.model.lora import DEFAULT_TARGETS, inject_lora
from xdg_filter.model.precision import autocast_dtype
from xdg_filter.model.weights import infer_backbone, load_da3_backbone, load_strict, read_checkpoint

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MATCH_CLASS = 1  # logit index of "same surface / true match" (label 1 in training)


@dataclass(frozen=True)
class XDGConfig:
    backbone: str = "base"  # a key of DA3_CONFIGS
    lora_rank: int = 8
    lora_alpha: float = 16.0
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = DEFAULT_TARGETS
    fusion_ratio: float = 4.0  # fusion MLP hidden width = ratio x C_e
    head_dim: int = 768
    head_dropout: float = 0.1
    num_classes: int = 2


class CameraTokenClassifier(nn.Module):
    """Per-stage projection + norm, mean over stages x views, then the classification MLP."""

    def __init__(self, token_dim: int, num_stages: int, dim: int, dropout: float, classes: int):
        super().__init__()
        self.stage_projs = nn.ModuleList(nn.Linear(token_dim, dim) for _ in range(num_stages))
        self.stage_norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(num_stages))
        self.proj = nn.Sequential(
            nn.LayerNorm(dim),
            nn.Linear(dim, dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(dim, classes),
        )

    def forward(self, stage_tokens: Sequence[Tensor]) -> Tensor:
        """stage_tokens: one (B, V, C_e) tensor per stage -> logits (B, classes)."""
        stages = zip(stage_tokens, self.stage_projs, self.stage_norms, strict=True)
        projected = [norm(proj(tokens)) for tokens, proj, norm in stages]
        pooled = torch.cat(projected, dim=1).mean(dim=1)  # (B, stages x V, dim) -> (B, dim)
        return self.proj(pooled)


class _FeatureNet(nn.Module):
    """Only a name: the reference nests DA3 as ``backbone.feature_net.pretrained``, and so must
    we for the official checkpoint to load by key."""

    def __init__(self, vit: DA3Backbone):
        super().__init__()
        self.feature_net = nn.ModuleDict({"pretrained": vit})


class XDGClassifier(nn.Module):
    def __init__(self, config: XDGConfig | None = None):
        super().__init__()
        self.config = config = config or XDGConfig()
        if config.backbone not in DA3_CONFIGS:
            sizes = ", ".join(DA3_CONFIGS)
            raise ValueError(f"unknown backbone {config.backbone!r}: one of {sizes}")
        vit = DA3Backbone(DA3_CONFIGS[config.backbone])
        inject_lora(
            vit, config.lora_targets, config.lora_rank, config.lora_alpha, config.lora_dropout
        )
        self.backbone = _FeatureNet(vit)
        token_dim = vit.config.camera_token_dim
        hidden = int(config.fusion_ratio * token_dim)
        self.raw_agg_mlp = nn.Sequential(
            nn.Linear(2 * token_dim, hidden), nn.GELU(), nn.Linear(hidden, token_dim)
        )
        self.classifier = CameraTokenClassifier(
            token_dim,
            len(vit.config.out_layers),
            config.head_dim,
            config.head_dropout,
            config.num_classes,
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(3, 1, 1), persistent=False)
        self.inference_dtype: str | torch.dtype = "auto"  # predict()'s default autocast dtype
        # As trained: DA3 frozen except its LoRA adapters and the learned camera tokens.
        for name, parameter in vit.named_parameters():
            parameter.requires_grad_(".lora_" in name or name == "camera_token")

    @property
    def da3(self) -> DA3Backbone:
        return self.backbone.feature_net["pretrained"]

    def camera_tokens(self, images: Tensor) -> list[Tensor]:
        """images (B, 2, 3, H, W) in [0, 1] -> per stage (2B, 2, C_e): rows [:B] order A, B and
        rows [B:] order B, A."""
        images = (images - self.mean) / self.std
        both_orders = torch.cat((images, images.flip(dims=[1])), dim=0)
        return self.da3(both_orders)

    def fuse(self, stage_tokens: Sequence[Tensor]) -> list[Tensor]:
        """Per stage (2B, 2, C_e) -> (B, 2, C_e): the reversed pass realigned to A, B, fused."""
        fused = []
        for tokens in stage_tokens:
            half = tokens.shape[0] // 2
            forward, reversed_realigned = tokens[:half], tokens[half:].flip(dims=[1])
            fused.append(self.raw_agg_mlp(torch.cat((forward, reversed_realigned), dim=-1)))
        return fused

    def forward(self, images: Tensor) -> Tensor:
        """images (B, 2, 3, H, W) in [0, 1], H and W multiples of 14 -> logits (B, 2)."""
        return self.classifier(self.fuse(self.camera_tokens(images)))

    @torch.inference_mode()
    def predict(self, pairs: Tensor | Sequence[tuple[Tensor, Tensor]], dtype=None) -> Tensor:
        """p(match) for image pairs, (B,) float32 on the CPU.

        ``pairs``: (B, 2, 3, H, W), float in [0, 1] or uint8 in [0, 255] (divided by 255 on the
        model's device), or a sequence of (image_a, image_b) tensors of shape (3, H, W).
        ``dtype``: the autocast dtype (see ``autocast_dtype``), by default ``inference_dtype``;
        the weights stay fp32.
        """
        if not isinstance(pairs, Tensor):
            pairs = torch.stack([torch.stack(tuple(pair)) for pair in pairs])
        device = self.mean.device
        images = pairs.to(device, non_blocking=True)
        images = images.float() / 255 if images.dtype == torch.uint8 else images.float()
        was_training = self.training
        self.eval()
        try:
            amp = autocast_dtype(device, self.inference_dtype if dtype is None else dtype)
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                logits = self(images)
        finally:
            self.train(was_training)
        return logits.float().softmax(dim=-1)[:, MATCH_CLASS].cpu()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "auto",
        dtype: str | torch.dtype = "auto",
        config: XDGConfig | None = None,
    ):
        """The model with an XDG checkpoint's weights (loaded strictly), in eval mode on ``device``.

        ``dtype`` becomes ``predict``'s autocast dtype. The backbone size is read off the
        checkpoint unless ``config`` is given. Accepted files: ``weights.read_checkpoint``.
        """
        device = resolve_device(device)
        autocast_dtype(device, dtype)  # an unknown dtype fails before the file is read
        state_dict = read_checkpoint(path)
        model = cls(config or XDGConfig(backbone=infer_backbone(state_dict, path)))
        load_strict(model, state_dict, source=path)
        model.inference_dtype = dtype
        return model.to(device).eval()

    @classmethod
    def from_da3_checkpoint(cls, path: str | Path, config: XDGConfig | None = None):
        """A fresh model for fine-tuning on an official DA3 hub checkpoint's backbone.

        ``model.backbone.pretrained.*`` fills DA3 (strictly); LoRA adapters keep their
        zero-effect initialisation and the fusion MLP and head stay freshly initialised.
        """
        state_dict = read_checkpoint(path)
        model = cls(config or XDGConfig(backbone=infer_backbone(state_dict, path)))
        load_da3_backbone(model.da3, state_dict, source=path)
        return model


def resolve_device(spec: str | torch.device = "auto") -> torch.device:
    """'auto' (CUDA if available, else CPU), 'cpu', 'cuda' or 'cuda:N' -> a checked device."""
    if isinstance(spec, torch.device):
        spec = str(spec)
    if spec == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except RuntimeError as err:
        raise ValueError(f"unknown device {spec!r}: use auto, cpu, cuda or cuda:N") from err
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {spec!r}: use auto, cpu, cuda or cuda:N")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {spec!r} requested but CUDA is not available")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {spec!r}: only {torch.cuda.device_count()} CUDA device(s)")
    return device
