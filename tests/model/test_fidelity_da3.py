"""Fidelity: our DA3 backbone against the official one, with shared random weights.

Needs the official model code, installed without its heavy dependencies:

    pip install --no-deps depth-anything-3==0.1.1
    pip install einops addict omegaconf

(``depth_anything_3.model.dinov2`` is imported through ``depth_anything_3/model/__init__.py``,
which needs omegaconf and addict; the ViT itself needs einops.) The test does not skip when they
are missing: CI must run it.
"""

from __future__ import annotations

import pytest
import torch
from helpers.random_models import randomise_

from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.weights import load_da3_backbone
from xdg_filter.model.xdg import XDGClassifier, XDGConfig

try:
    from depth_anything_3.model.dinov2.dinov2 import DinoV2
except ImportError as err:  # a clear instruction rather than a skip
    raise ImportError(
        "the fidelity test needs the official DA3 code: pip install --no-deps "
        "depth-anything-3==0.1.1 && pip install einops addict omegaconf"
    ) from err

OFFICIAL_NAMES = {"small": "vits", "base": "vitb"}
TOLERANCE = 1e-4  # fp32, CPU


def official_backbone(size: str, seed: int = 0):
    """The official DinoV2 wrapper as ``configs/da3-{size}.yaml`` builds it; random weights."""
    torch.manual_seed(seed)
    official = DinoV2(
        OFFICIAL_NAMES[size],
        out_layers=[5, 7, 9, 11],
        alt_start=4,
        qknorm_start=4,
        rope_start=4,
        cat_token=True,
    )
    return randomise_(official, seed).eval()


def both_orders(height: int, width: int, seed: int = 0) -> torch.Tensor:
    """[[a, b], [b, a]]: (2, 2, 3, H, W), as XDG runs a pair."""
    a, b = torch.randn(2, 3, height, width, generator=torch.Generator().manual_seed(seed))
    return torch.stack((torch.stack((a, b)), torch.stack((b, a))))


@pytest.fixture(scope="module", params=["small", "base"])
def backbones(request):
    official = official_backbone(request.param)
    ours = DA3Backbone(request.param).eval()
    ours.load_state_dict(official.pretrained.state_dict(), strict=True)
    return official, ours


@pytest.mark.slow
@pytest.mark.parametrize(("height", "width"), [(560, 560), (280, 420)])
def test_camera_tokens_match_the_official_backbone(backbones, height, width):
    official, ours = backbones
    x = both_orders(height, width)
    with torch.inference_mode():
        (expected_layers, _aux) = official(x)
        actual = ours(x)
    assert len(actual) == len(expected_layers) == 4
    for (_patches, expected), got in zip(expected_layers, actual, strict=True):
        assert got.shape == expected.shape == (2, 2, 2 * ours.config.embed_dim)
        assert (got - expected).abs().max().item() <= TOLERANCE


def test_our_state_dict_has_exactly_the_official_keys_and_shapes(backbones):
    official, ours = backbones
    theirs = {k: v.shape for k, v in official.pretrained.state_dict().items()}
    assert {k: v.shape for k, v in ours.state_dict().items()} == theirs


def test_a_da3_hub_checkpoint_in_xdg_gives_the_official_camera_tokens():
    """Through the hub-key mapping and the LoRA wrappers (zero-initialised: no effect yet)."""
    official = official_backbone("small", seed=1)
    hub = {f"model.backbone.pretrained.{k}": v for k, v in official.pretrained.state_dict().items()}
    model = XDGClassifier(XDGConfig(backbone="small")).eval()
    load_da3_backbone(model.da3, hub)
    x = both_orders(126, 182, seed=2)
    with torch.inference_mode():
        expected = [camera for _, camera in official(x)[0]]
        actual = model.da3(x)
    for e, a in zip(expected, actual, strict=True):
        assert (a - e).abs().max().item() <= TOLERANCE
