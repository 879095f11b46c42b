"""The DA3 backbone: official sizes and key names, camera-token outputs, block ranges."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers.random_models import RESOLUTION, randomise_

from xdg_filter.model.da3 import DA3_CONFIGS, DA3Backbone, count_parameters

SPEC = Path(__file__).parents[3] / "shared" / "spec" / "da3_base_checkpoint_keys.tsv"


@pytest.fixture(scope="module")
def small() -> DA3Backbone:
    torch.manual_seed(0)
    return randomise_(DA3Backbone("small"), seed=3).eval()


def images(batch: int, views: int, height=RESOLUTION, width=RESOLUTION, seed=0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(batch, views, 3, height, width, generator=generator)


@pytest.mark.parametrize(
    ("name", "parameters"), [("small", 22_059_008), ("base", 86_583_296), ("large", 304_373_760)]
)
def test_each_size_has_the_official_parameter_count(name, parameters):
    with torch.device("meta"):
        assert count_parameters(DA3Backbone(name)) == parameters


def test_base_is_the_default_size():
    with torch.device("meta"):
        assert DA3Backbone().config == DA3_CONFIGS["base"]


@pytest.mark.skipif(not SPEC.is_file(), reason="the shared spec folder is not checked out")
def test_base_state_dict_has_the_official_hub_keys_and_shapes():
    prefix = "model.backbone.pretrained."
    official = {}
    for line in SPEC.read_text().splitlines():
        key, shape, _ = line.split("\t")
        if key.startswith(prefix):
            dims = shape.strip("(,)").split(",")
            official[key.removeprefix(prefix)] = tuple(int(d) for d in dims)
    with torch.device("meta"):
        ours = {k: tuple(v.shape) for k, v in DA3Backbone("base").state_dict().items()}
    assert ours == official


@pytest.fixture(scope="module")
def both_orders(small) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """[[a, b], [b, a]] and its camera tokens, computed once for the module."""
    a, b = images(1, 1, seed=1), images(1, 1, seed=2)
    x = torch.cat((torch.cat((a, b), dim=1), torch.cat((b, a), dim=1)))
    with torch.inference_mode():
        return x, small(x)


def test_camera_tokens_are_twice_the_embedding_wide_at_every_out_layer(small, both_orders):
    _, tokens = both_orders
    assert len(tokens) == len(small.config.out_layers) == 4
    assert all(t.shape == (2, 2, 2 * 384) for t in tokens)


def test_camera_token_is_last_local_output_then_global_output_unnormalised(small):
    with torch.inference_mode():
        state = small.run_blocks(small.embed(images(1, 2)), end=6)
        local_before, global_after = state.local_tokens, state.tokens
    assert not small.is_global(4) and small.is_global(5)
    camera = state.camera_tokens[5]
    torch.testing.assert_close(camera[..., :384], local_before[:, :, 0], rtol=0, atol=0)
    torch.testing.assert_close(camera[..., 384:], global_after[:, :, 0], rtol=0, atol=0)


def test_running_blocks_in_ranges_equals_one_pass(small, both_orders):
    x, whole = both_orders
    with torch.inference_mode():
        state = small.embed(x)
        for end in (2, 4, 5, 9, 12):
            state = small.run_blocks(state, end)
    for stage, expected in zip(small.config.out_layers, whole, strict=True):
        torch.testing.assert_close(state.camera_tokens[stage], expected, rtol=0, atol=0)


def test_blocks_before_the_camera_token_depend_only_on_the_image(small):
    """A per-image prefix (blocks 0-3), stacked into pairs, reproduces the joint run."""
    a, b = images(1, 1, seed=1), images(1, 1, seed=2)
    with torch.inference_mode():
        prefix_a = small.run_blocks(small.embed(a), end=small.config.alt_start).tokens
        prefix_b = small.run_blocks(small.embed(b), end=small.config.alt_start).tokens
        joint = small.run_blocks(small.embed(torch.cat((a, b), dim=1)), end=4).tokens
    torch.testing.assert_close(torch.cat((prefix_a, prefix_b), dim=1), joint, atol=1e-5, rtol=0)


def test_the_first_view_is_the_reference_view(both_orders):
    """Swapping the views changes the tokens: view 0 gets the reference camera token."""
    _, tokens = both_orders
    ab, ba = tokens[-1][:1], tokens[-1][1:]
    assert (ab.flip(dims=[1]) - ba).abs().max() > 1e-3


def test_non_square_pos_embed_keeps_rows_along_the_image_height(small):
    """A pos-embed encoding the pre-training row index must vary down the rows, not across."""
    rows = torch.arange(37, dtype=torch.float32).view(37, 1, 1).expand(37, 37, 384)
    backbone = DA3Backbone("small")
    with torch.no_grad():
        backbone.pos_embed[0, 1:] = rows.reshape(-1, 384)
    pos = backbone.interpolate_pos_embed((3, 9), torch.float32)[0, 1:, 0].view(3, 9)
    assert torch.allclose(pos, pos[:, :1].expand(3, 9))  # constant along each row
    assert pos[0, 0] < pos[1, 0] < pos[2, 0]  # increasing with the row


def test_pos_embed_is_used_as_learned_at_518_pixels():
    backbone = DA3Backbone("small")
    torch.testing.assert_close(
        backbone.interpolate_pos_embed((37, 37), torch.float32), backbone.pos_embed
    )


def test_non_square_images_give_camera_tokens(small):
    with torch.inference_mode():
        tokens = small(images(1, 2, height=70, width=126))
    assert tokens[0].shape == (1, 2, 768) and torch.isfinite(tokens[-1]).all()


def test_an_image_size_off_the_patch_grid_is_refused(small):
    with pytest.raises(ValueError, match="multiple of 14"):
        small(images(1, 2, height=100, width=112))


def test_groups_of_three_views_are_refused(small):
    with pytest.raises(ValueError, match="only pairs"):
        small(images(1, 3))


def test_rope_tables_kept_from_an_inference_pass_do_not_break_training(small, both_orders):
    """The RoPE tables are kept per position set; tables made under inference_mode (the engine)
    must not be reused where autograd records (xdg-filter train on the same model)."""
    x, expected = both_orders  # computed under inference_mode: its tables are kept
    weight = small.blocks[-1].attn.qkv.weight
    try:
        with torch.enable_grad():
            weight.requires_grad_(True)
            tokens = small(x)
            sum(t.sum() for t in tokens).backward()
        assert weight.grad is not None
        for got, want in zip(tokens, expected, strict=True):
            torch.testing.assert_close(got.detach(), want)
    finally:
        small.zero_grad(set_to_none=True)
