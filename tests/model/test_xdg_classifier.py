"""The XDG classifier against its equations: layout, both orders, realignment, pooling, class."""

from __future__ import annotations

import copy
import math

import pytest
import torch
import torch.nn.functional as F
from helpers.random_models import RESOLUTION

from xdg_filter.model.precision import autocast_dtype, cpu_flags, cpu_has_native_bf16
from xdg_filter.model.xdg import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    MATCH_CLASS,
    XDGClassifier,
    resolve_device,
)


@pytest.fixture(scope="module")
def base_on_meta() -> XDGClassifier:
    with torch.device("meta"):
        return XDGClassifier()


def test_the_state_dict_has_the_official_xdg_layout(base_on_meta):
    shapes = {k: tuple(v.shape) for k, v in base_on_meta.state_dict().items()}
    assert len(shapes) == 329
    vit = "backbone.feature_net.pretrained."
    assert shapes[vit + "camera_token"] == (1, 2, 768)
    assert shapes[vit + "blocks.0.attn.qkv.linear.weight"] == (2304, 768)
    assert shapes[vit + "blocks.11.attn.qkv.lora_a.weight"] == (8, 768)
    assert shapes[vit + "blocks.11.attn.qkv.lora_b.weight"] == (2304, 8)
    assert shapes[vit + "blocks.4.attn.q_norm.weight"] == (64,)
    assert vit + "blocks.3.attn.q_norm.weight" not in shapes
    assert shapes["raw_agg_mlp.0.weight"] == (6144, 3072)
    assert shapes["raw_agg_mlp.2.weight"] == (1536, 6144)
    assert shapes["classifier.stage_projs.3.weight"] == (768, 1536)
    assert shapes["classifier.stage_norms.3.weight"] == (768,)
    assert shapes["classifier.proj.1.weight"] == (768, 768)
    assert shapes["classifier.proj.4.weight"] == (2, 768)
    assert sum(1 for k in shapes if ".lora_a." in k) == 48


def test_parameter_counts_match_the_reference(base_on_meta):
    parameters = list(base_on_meta.parameters())
    assert sum(p.numel() for p in parameters) == 121_403_650
    trainable = sum(p.numel() for p in parameters if p.requires_grad)
    assert trainable == 34_821_890  # LoRA + camera token + fusion MLP + head


@pytest.fixture(scope="module")
def one_pass(small_xdg):
    """Two uint8-valued pairs, their camera tokens and logits: computed once for the module."""
    generator = torch.Generator().manual_seed(1)
    pixels = torch.randint(0, 256, (2, 2, 3, RESOLUTION, RESOLUTION), generator=generator)
    pixels = pixels.to(torch.uint8)
    with torch.inference_mode():
        images = pixels.float() / 255
        return pixels, images, small_xdg.camera_tokens(images), small_xdg(images)


def test_the_view_order_is_both_ways_in_one_batch(small_xdg, one_pass):
    _, images, tokens, _ = one_pass
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    with torch.inference_mode():
        reversed_only = small_xdg.da3(((images - mean) / std)[1:].flip(dims=[1]))
    assert tokens[0].shape == (4, 2, 768)  # 2B groups: rows 2, 3 are the pairs reversed
    for stage, reference in zip(tokens, reversed_only, strict=True):
        torch.testing.assert_close(stage[3:], reference, atol=1e-5, rtol=1e-4)


def test_the_reversed_pass_is_realigned_to_the_canonical_order(small_xdg):
    """If the backbone were order-equivariant, both halves of the fusion input would agree."""
    forward = torch.randn(3, 2, 768)
    tokens = torch.cat((forward, forward.flip(dims=[1])))  # rows B: order (B, A)
    with torch.inference_mode():
        fused = small_xdg.fuse([tokens])[0]
        expected = small_xdg.raw_agg_mlp(torch.cat((forward, forward), dim=-1))
    torch.testing.assert_close(fused, expected)


def head_by_equations(model: XDGClassifier, stage_tokens: list[torch.Tensor]) -> torch.Tensor:
    """The method section written out with functional ops and the model's own weights."""
    mlp, head = model.raw_agg_mlp, model.classifier
    pooled = []
    for s, cam in enumerate(stage_tokens):  # cam: (2B, 2, C_e)
        b = cam.shape[0] // 2
        x = torch.cat((cam[:b], torch.flip(cam[b:], dims=[1])), dim=-1)  # (B, 2, 2 C_e)
        x = F.linear(F.gelu(F.linear(x, mlp[0].weight, mlp[0].bias)), mlp[2].weight, mlp[2].bias)
        proj, norm = head.stage_projs[s], head.stage_norms[s]
        t = F.linear(x, proj.weight, proj.bias)
        pooled.append(F.layer_norm(t, (t.shape[-1],), norm.weight, norm.bias, eps=1e-5))
    z = torch.cat(pooled, dim=1)  # (B, 4 stages x 2 views, 768)
    assert z.shape[1] == 8
    z = z.mean(dim=1)
    p = head.proj
    z = F.layer_norm(z, (z.shape[-1],), p[0].weight, p[0].bias, eps=1e-5)
    z = F.gelu(F.linear(z, p[1].weight, p[1].bias), approximate="none")
    return F.linear(z, p[4].weight, p[4].bias)  # dropout is the identity at inference


def test_logits_follow_the_method_equations(small_xdg, one_pass):
    _, _, tokens, logits = one_pass
    with torch.inference_mode():
        expected = head_by_equations(small_xdg, tokens)
    assert logits.shape == (2, 2)
    torch.testing.assert_close(logits, expected, atol=1e-5, rtol=1e-4)


def test_pooling_weighs_every_stage_and_view_equally(small_xdg):
    tokens = [torch.randn(1, 2, 768) for _ in range(4)]
    head = small_xdg.classifier
    with torch.inference_mode():
        stages = zip(tokens, head.stage_projs, head.stage_norms, strict=True)
        per_token = [norm(proj(t)) for t, proj, norm in stages]
        mean = torch.stack([view for t in per_token for view in t[0]]).mean(dim=0)
        torch.testing.assert_close(head(tokens), head.proj(mean[None]))


def test_p_match_is_the_softmax_of_class_one(small_xdg, one_pass):
    _, _, tokens, _ = one_pass
    head = copy.deepcopy(small_xdg.classifier)
    with torch.no_grad():
        head.proj[4].weight.zero_()
        head.proj[4].bias.copy_(torch.tensor([0.0, 3.0]))
        logits = head(small_xdg.fuse(tokens))
    assert MATCH_CLASS == 1
    p = logits.softmax(dim=-1)[:, MATCH_CLASS]
    torch.testing.assert_close(p, torch.full((2,), 1 / (1 + math.exp(-3.0))))


def test_predict_returns_p_match_for_uint8_float_or_listed_pairs(small_xdg, one_pass):
    pixels, images, _, logits = one_pass
    p = small_xdg.predict(pixels)
    assert p.shape == (2,) and p.dtype == torch.float32 and not p.requires_grad
    torch.testing.assert_close(p, logits.softmax(-1)[:, 1])
    torch.testing.assert_close(small_xdg.predict(images[:1]), p[:1])
    torch.testing.assert_close(small_xdg.predict([(a, b) for a, b in pixels[1:]]), p[1:])


def test_predict_runs_in_eval_mode_and_restores_training_mode(small_xdg, one_pass):
    pixels, _, _, logits = one_pass
    model = copy.deepcopy(small_xdg).train()
    p = model.predict(pixels[:1])
    assert model.training
    torch.testing.assert_close(p, logits[:1].softmax(-1)[:, 1])


def test_p_is_not_exactly_symmetric_in_the_two_images(small_xdg, one_pass):
    """The shared fusion MLP is not exactly symmetric in A and B (as in the reference)."""
    _, images, _, logits = one_pass
    swapped = small_xdg.predict(images[:1].flip(dims=[1]))
    assert not torch.equal(logits[:1].softmax(-1)[:, 1], swapped)


def test_auto_is_bf16_on_a_cpu_with_native_bf16_and_on_cuda_from_ampere():
    cpu = torch.device("cpu")
    assert autocast_dtype(cpu, "auto") is (torch.bfloat16 if cpu_has_native_bf16() else None)
    assert autocast_dtype(cpu, "fp32") is None
    assert autocast_dtype(cpu, "bf16") is torch.bfloat16
    assert autocast_dtype(cpu, torch.float16) is torch.float16
    with pytest.raises(ValueError, match="unknown dtype"):
        autocast_dtype(cpu, "int8")
    if torch.cuda.is_available():
        cuda = torch.device("cuda")
        major, _ = torch.cuda.get_device_capability(cuda)
        expected = torch.bfloat16 if major >= 8 else torch.float16
        assert autocast_dtype(cuda, "auto") is expected


def test_native_bf16_is_read_off_the_amx_or_avx512_bf16_cpu_flags(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu avx512f amx_bf16 amx_tile\n")
    assert {"amx_bf16", "avx512f"} <= cpu_flags(cpuinfo)
    assert cpu_flags(tmp_path / "absent") == set()
    assert cpu_has_native_bf16() == bool(cpu_flags() & {"amx_bf16", "avx512_bf16"})


def test_devices_are_checked():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="use auto, cpu, cuda"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda:0")
