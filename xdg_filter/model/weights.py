"""XDG checkpoints: how they are read, and strict loading by key (where they are found:
:mod:`xdg_filter.weights`).

- Reading: ``torch.load(..., weights_only=True)`` always (a pickle that would run code is refused)
  or safetensors when the optional ``safetensors`` package is installed. The state dict may sit
  under ``dec``, ``state_dict`` or ``model``, or be the file itself; keys may carry ``module.``
  and ``model.`` prefixes (DDP, Lightning), as the reference loaders accept.
- Loading is strict: any missing, unexpected or mis-shaped key is an error that lists them, so
  a renamed layer can never silently stay random.
"""

from __future__ import annotations

import argparse
import pickle
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from xdg_filter.errors import WeightsError

LAYOUT_KEYS = ("dec", "state_dict", "model")  # in the reference loader's order
PREFIXES = ("module.", "model.")
DA3_MARKER = "backbone.pretrained."  # DA3 hub keys: model.backbone.pretrained.<vit key>
_WIDTH_TO_BACKBONE = {384: "small", 768: "base", 1024: "large"}


# --- reading files ------------------------------------------------------------------------------


def read_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """The flat tensor state dict in a checkpoint file (layout unwrapped, prefixes kept)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    if _is_safetensors(path):
        return _read_safetensors(path)
    return unwrap_layout(_torch_load(path), path)


def unwrap_layout(checkpoint: object, source: str | Path = "checkpoint") -> dict[str, Tensor]:
    """Take the state dict from under ``dec``, ``state_dict`` or ``model``, or the dict itself."""
    if isinstance(checkpoint, Mapping):
        for key in LAYOUT_KEYS:
            if isinstance(checkpoint.get(key), Mapping):
                checkpoint = checkpoint[key]
                break
    if not isinstance(checkpoint, Mapping) or not checkpoint:
        raise WeightsError(f"{source}: no state dict found (expected a dict of tensors)")
    odd_keys = sorted(repr(k) for k in checkpoint if not isinstance(k, str))
    if odd_keys:
        raise WeightsError(
            f"{source}: not a state dict; keys that are not strings: {_format_keys(odd_keys)}"
        )
    others = sorted(str(k) for k, v in checkpoint.items() if not isinstance(v, Tensor))
    if others:
        raise WeightsError(
            f"{source}: not a state dict; entries that are not tensors: {_format_keys(others)}"
        )
    return dict(checkpoint)


def _is_safetensors(path: Path) -> bool:
    if path.suffix == ".safetensors":
        return True
    try:
        with path.open("rb") as f:
            head = f.read(9)
    except OSError as err:  # EIO, EACCES: unreadable, whatever it holds
        raise WeightsError(f"cannot read {path}: {err.strerror or err}") from None
    # safetensors: an 8-byte little-endian header length, then the JSON header.
    return len(head) == 9 and head[8:9] == b"{" and not head.startswith((b"PK", b"\x80"))


def _read_safetensors(path: Path) -> dict[str, Tensor]:
    try:
        from safetensors.torch import load_file
    except ImportError:
        raise WeightsError(
            f"{path} is a safetensors file; reading it needs the safetensors package "
            "(pip install safetensors)"
        ) from None
    try:
        return load_file(str(path))
    except Exception as err:  # SafetensorError and friends: the file is damaged
        raise WeightsError(f"cannot read {path}: corrupted safetensors file ({err})") from None


def _torch_load(path: Path) -> object:
    try:
        # Lightning checkpoints pickle their hyper-parameters as an argparse.Namespace, which only
        # sets attributes: safe to allow. Everything else that is not a tensor is refused.
        with torch.serialization.safe_globals([argparse.Namespace]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        detail = _weights_only_detail(str(err))
        if "GLOBAL" in detail:
            raise WeightsError(
                f"refusing to load {path}: it contains Python objects that could run code when "
                f"unpickled ({detail}). Only plain tensor checkpoints are accepted."
            ) from None
        raise WeightsError(f"cannot read {path}: not a valid checkpoint ({detail})") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile) as err:
        reason = str(err).split(". ")[0] or type(err).__name__
        raise WeightsError(f"cannot read {path}: corrupted or truncated file ({reason})") from None
    except Exception as err:  # torch's weights-only unpickler on garbage: KeyError, IndexError...
        raise WeightsError(
            f"cannot read {path}: not a valid checkpoint ({type(err).__name__}: {err})"
        ) from None


def _weights_only_detail(message: str) -> str:
    """The one informative line of torch's long weights_only error."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    for line in lines:
        if "GLOBAL" in line or "Unsupported" in line:
            return line
    return lines[-1] if lines else "unreadable pickle"


# --- strict loading -----------------------------------------------------------------------------


def align_prefixes(state_dict: Mapping[str, Tensor], expected: Iterable[str]) -> dict[str, Tensor]:
    """Strip ``module.`` / ``model.`` prefixes (at most 3 levels) to best match ``expected``.

    Of all stripping candidates, the one sharing the most keys with ``expected`` wins; ties go to
    the least stripped. The reference loader does the same.
    """
    expected = set(expected)
    candidates = frontier = [dict(state_dict)]
    for _ in range(3):
        frontier = [
            {k.removeprefix(prefix): v for k, v in candidate.items()}
            for candidate in frontier
            for prefix in PREFIXES
            if any(k.startswith(prefix) for k in candidate)
        ]
        candidates = candidates + frontier
    return max(candidates, key=lambda c: len(expected & c.keys()))


def check_keys(
    module: nn.Module, state_dict: Mapping[str, Tensor], allow_missing: Iterable[str] = ()
) -> tuple[list[str], list[str], list[str]]:
    """(missing, unexpected, mismatched shapes) of ``state_dict`` against ``module``."""
    expected = module.state_dict()
    allowed = set(allow_missing)
    missing = sorted(set(expected) - set(state_dict) - allowed)
    unexpected = sorted(set(state_dict) - set(expected))
    shapes = sorted(
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in state_dict.items()
        if k in expected and v.shape != expected[k].shape
    )
    return missing, unexpected, shapes


def load_strict(module: nn.Module, state_dict: Mapping[str, Tensor], source="checkpoint") -> None:
    """Load an XDG state dict into ``module``; any key mismatch raises, listing the keys."""
    aligned = align_prefixes(state_dict, module.state_dict())
    missing, unexpected, shapes = check_keys(module, aligned)
    if missing or unexpected or shapes:
        hint = ""
        if any(DA3_MARKER in k for k in unexpected) and not any(".lora_" in k for k in aligned):
            hint = "\nThis looks like a DA3 hub checkpoint: use XDGClassifier.from_da3_checkpoint."
        raise WeightsError(_mismatch_message(source, missing, unexpected, shapes) + hint)
    module.load_state_dict(aligned, strict=True)


def load_da3_backbone(vit: nn.Module, state_dict: Mapping[str, Tensor], source="checkpoint"):
    """Load an official DA3 hub checkpoint (``model.backbone.pretrained.*``) into a LoRA-wrapped
    DA3 backbone; its heads and camera encoder/decoder are ignored, LoRA keys stay as they are.

    A wrapped layer's weights move under ``.linear``: ``attn.qkv.weight`` ->
    ``attn.qkv.linear.weight``. Every other backbone key must be present, with its shape.
    """
    backbone = {k.split(DA3_MARKER, 1)[1]: v for k, v in state_dict.items() if DA3_MARKER in k}
    if not backbone:
        raise WeightsError(f"{source}: no model.backbone.pretrained.* keys; not a DA3 checkpoint")
    expected = vit.state_dict()
    mapped = {}
    for key, value in backbone.items():
        parent, _, leaf = key.rpartition(".")
        wrapped = f"{parent}.linear.{leaf}"
        mapped[wrapped if key not in expected and wrapped in expected else key] = value
    lora = [k for k in expected if ".lora_" in k]
    missing, unexpected, shapes = check_keys(vit, mapped, allow_missing=lora)
    if missing or unexpected or shapes:
        raise WeightsError(_mismatch_message(source, missing, unexpected, shapes))
    vit.load_state_dict(mapped, strict=False)


def infer_backbone(state_dict: Mapping[str, Tensor], source="checkpoint") -> str:
    """The DA3 size (a DA3_CONFIGS key) a checkpoint was made for, from its embedding width."""
    for key, value in state_dict.items():
        if key.endswith("pretrained.pos_embed") and value.ndim == 3:
            width = value.shape[-1]
            if width in _WIDTH_TO_BACKBONE:
                return _WIDTH_TO_BACKBONE[width]
            raise WeightsError(f"{source}: unknown DA3 embedding width {width}")
    raise WeightsError(f"{source}: no '*pretrained.pos_embed' key; not an XDG or DA3 checkpoint")


def _mismatch_message(source, missing, unexpected, shapes) -> str:
    parts = [f"{source} does not match the model"]
    if missing:
        parts.append(f"missing keys ({len(missing)}): {_format_keys(missing)}")
    if unexpected:
        parts.append(f"unexpected keys ({len(unexpected)}): {_format_keys(unexpected)}")
    if shapes:
        parts.append(f"shape mismatches ({len(shapes)}): {_format_keys(shapes)}")
    return "\n  ".join(parts)


def _format_keys(keys: list[str], limit: int = 12) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... and {len(keys) - limit} more" if len(keys) > limit else "")
