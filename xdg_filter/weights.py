"""Where the XDG weights are, and how to get them (``xdg-filter weights``).

Resolution: ``--weights PATH`` > ``$XDG_FILTER_WEIGHTS`` > ``~/.cache/xdg-filter/xdg.pth``
(``$XDG_CACHE_HOME`` honoured). The released file is ``xdg.pth`` on the Hugging Face hub
repository ``xtcpete/xdg``, downloadable when ``huggingface_hub`` is installed. Reading and
strict loading are :mod:`xdg_filter.model.weights`; this module sits above the model, so the
model never imports it.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from xdg_filter.errors import WeightsError

HF_REPO_ID = "xtcpete/xdg"
HF_FILENAME = "xdg.pth"
HF_REVISION = "0d7703d9da5afb6b7a9d0c7178f4a5ee8e83b388"  # pinned by the reference's checkpoints.py
WEIGHTS_ENV = "XDG_FILTER_WEIGHTS"


@dataclass(frozen=True)
class WeightsLocation:
    path: Path
    source: str  # "--weights", "XDG_FILTER_WEIGHTS" or "user cache"


def default_cache_path() -> Path:
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache) / "xdg-filter" / HF_FILENAME


def find_weights(path: str | Path | None = None) -> WeightsLocation | None:
    """The first of --weights, $XDG_FILTER_WEIGHTS, the user cache; None if none is set up.

    A path the user named explicitly (flag or variable) that does not exist is an error, not a
    reason to fall through to another file.
    """
    if path is not None:
        if not Path(path).is_file():
            raise WeightsError(f"--weights {path}: file not found")
        return WeightsLocation(Path(path), "--weights")
    env = os.environ.get(WEIGHTS_ENV)
    if env:
        if not Path(env).is_file():
            raise WeightsError(f"{WEIGHTS_ENV}={env}: file not found")
        return WeightsLocation(Path(env), WEIGHTS_ENV)
    cache = default_cache_path()
    return WeightsLocation(cache, "user cache") if cache.is_file() else None


def resolve_weights(path: str | Path | None = None) -> WeightsLocation:
    """Like find_weights, but no weights at all is an error saying how to get them."""
    location = find_weights(path)
    if location is None:
        raise WeightsError("no XDG weights found.\n" + how_to_get_weights())
    return location


def fingerprint(path: str | Path) -> str:
    """The first 16 hex digits of the file's sha256."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while chunk := f.read(1 << 22):
            digest.update(chunk)
    return digest.hexdigest()[:16]


def how_to_get_weights() -> str:
    cache = default_cache_path()
    url = f"https://huggingface.co/{HF_REPO_ID}/resolve/{HF_REVISION}/{HF_FILENAME}"
    try:
        import huggingface_hub  # noqa: F401

        download = "xdg-filter weights --download"
    except ImportError:
        download = "pip install 'xdg-filter[hub]', then xdg-filter weights --download"
    return (
        f"To get the official weights ({HF_FILENAME}, about 0.49 GB):\n"
        f"  - with network access: {download}\n"
        f"  - by hand (e.g. on another machine): download\n      {url}\n"
        f"    and save it as {cache}\n"
        f"    (or anywhere, then pass --weights PATH or set {WEIGHTS_ENV}=PATH)"
    )


def describe_weights(path: str | Path | None = None) -> str:
    """What ``xdg-filter weights`` prints: where it looks, what it found, how to get the file.

    A file the user named (``--weights`` or the variable) that is missing or does not load is
    a WeightsError, not a report: the command then exits 11, so a script can check a file.
    """
    env = os.environ.get(WEIGHTS_ENV)
    lines = [
        "XDG weights are looked for in this order:",
        f"  1. {'--weights PATH':<22}{path if path is not None else '(not given)'}",
        f"  2. {'$' + WEIGHTS_ENV:<22}{env or '(not set)'}",
        f"  3. {'user cache':<22}{default_cache_path()}",
    ]
    location = find_weights(path)
    if location is None:
        return "\n".join([*lines, "found: nothing", how_to_get_weights()])
    lines.append(f"found: {location.path} (from {location.source})")
    from xdg_filter.model.weights import infer_backbone, load_strict, read_checkpoint
    from xdg_filter.model.xdg import XDGClassifier, XDGConfig

    try:
        state_dict = read_checkpoint(location.path)
        backbone = infer_backbone(state_dict, location.path)
        load_strict(XDGClassifier(XDGConfig(backbone=backbone)), state_dict, location.path)
    except WeightsError as err:
        if location.source != "user cache":
            raise
        return "\n".join([*lines, f"  not loadable: {err}"])
    parameters = sum(v.numel() for v in state_dict.values())
    lines += [
        f"  size {location.path.stat().st_size / 1e6:.1f} MB, {len(state_dict)} tensors, "
        f"{parameters:,} parameters, DA3-{backbone} backbone",
        f"  sha256 {fingerprint(location.path)}",
        "  loads strictly: yes",
    ]
    return "\n".join(lines)


def download_weights(dest: str | Path | None = None, revision: str = HF_REVISION) -> Path:
    """Download the released xdg.pth from the hub (needs huggingface_hub) to ``dest``."""
    dest = Path(dest) if dest is not None else default_cache_path()
    try:
        from huggingface_hub import hf_hub_download
    except ImportError:
        raise WeightsError(
            "downloading needs huggingface_hub, which is not installed.\n" + how_to_get_weights()
        ) from None
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        downloaded = Path(
            hf_hub_download(HF_REPO_ID, HF_FILENAME, revision=revision, local_dir=dest.parent)
        )
    except Exception as err:  # network, auth, offline mode: all end with the same advice
        raise WeightsError(
            f"download of {HF_REPO_ID}/{HF_FILENAME} failed: {err}\n" + how_to_get_weights()
        ) from None
    if downloaded.resolve() != dest.resolve():
        os.replace(downloaded, dest)
    from xdg_filter.model.weights import read_checkpoint

    read_checkpoint(dest)  # a damaged download fails here, not at scoring time
    return dest
