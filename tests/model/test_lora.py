"""LoRA: the adapter equation, where it is injected, and merging."""

from __future__ import annotations

import copy

import torch
from helpers.random_models import RESOLUTION
from torch import nn

from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.lora import LoRALinear, inject_lora, merge_lora


def adapter(seed: int = 0) -> LoRALinear:
    torch.manual_seed(seed)
    lora = LoRALinear(nn.Linear(16, 24), rank=4, alpha=8.0, dropout=0.05)
    nn.init.normal_(lora.lora_b.weight)
    return lora.eval()


def test_a_fresh_adapter_leaves_the_layer_unchanged():
    linear = nn.Linear(16, 24)
    lora = LoRALinear(linear, rank=8, alpha=16.0).eval()
    x = torch.randn(5, 16)
    torch.testing.assert_close(lora(x), linear(x), rtol=0, atol=0)


def test_output_is_the_base_layer_plus_scaled_low_rank_update():
    lora = adapter()
    x = torch.randn(3, 7, 16)
    a, b = lora.lora_a.weight, lora.lora_b.weight
    expected = lora.linear(x) + (8.0 / 4) * (x @ a.T @ b.T)
    torch.testing.assert_close(lora(x), expected)


def test_dropout_applies_to_the_adapter_input_only_in_training():
    lora = adapter()
    x = torch.randn(64, 16)
    lora.train()
    torch.manual_seed(1)
    noisy = lora(x)
    lora.eval()
    assert not torch.allclose(noisy, lora(x))


def test_base_weights_are_frozen_and_the_adapter_trains():
    lora = adapter()
    assert not any(p.requires_grad for p in lora.linear.parameters())
    assert lora.lora_a.weight.requires_grad and lora.lora_b.weight.requires_grad


def test_every_qkv_proj_fc1_fc2_of_base_is_wrapped_but_not_the_patch_conv():
    with torch.device("meta"):
        backbone = DA3Backbone("base")
        assert inject_lora(backbone) == 48  # 12 blocks x 4 linears
    assert type(backbone.patch_embed.proj) is nn.Conv2d
    block = backbone.blocks[0]
    for layer in (block.attn.qkv, block.attn.proj, block.mlp.fc1, block.mlp.fc2):
        assert isinstance(layer, LoRALinear) and layer.rank == 8 and layer.scaling == 2.0
    assert block.attn.qkv.lora_a.weight.shape == (8, 768)
    assert block.attn.qkv.lora_b.weight.shape == (2304, 8)


def test_injecting_twice_does_not_wrap_an_adapter_again():
    with torch.device("meta"):
        backbone = DA3Backbone("small")
        inject_lora(backbone)
        assert inject_lora(backbone) == 0


def test_a_merged_layer_computes_the_same_function():
    lora = adapter()
    x = torch.randn(4, 16)
    merged = lora.merged()
    assert type(merged) is nn.Linear
    torch.testing.assert_close(merged(x), lora(x), atol=1e-6, rtol=1e-5)


def test_a_merged_backbone_equals_the_unmerged_one_within_fp_error(small_xdg):
    unmerged = small_xdg.da3
    merged = copy.deepcopy(unmerged)
    assert merge_lora(merged) == 48
    assert not any(isinstance(m, LoRALinear) for m in merged.modules())
    x = torch.randn(1, 2, 3, RESOLUTION, RESOLUTION, generator=torch.Generator().manual_seed(5))
    with torch.inference_mode():
        expected, actual = unmerged(x), merged(x)
    for e, a in zip(expected, actual, strict=True):
        assert (e - a).abs().max() <= 1e-4 * max(1.0, e.abs().max().item())
