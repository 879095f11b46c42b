"""The pair engine: the same p(match) as the plain model, with each image's prefix computed once."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import PAIRS, R, keyed_pairs, random_pixels, run

from xdg_filter.defaults import COMPILE_MIN_PAIRS
from xdg_filter.engine import FolderImages, MemoryImages, PairEngine
from xdg_filter.engine.batching import auto_batch_size, bytes_per_pair
from xdg_filter.engine.engine import _compile_pays
from xdg_filter.model.preprocess import to_tensor


def uncached_p(model, pixels, pairs) -> dict:
    stacked = torch.stack(
        [torch.stack([to_tensor(pixels[a]), to_tensor(pixels[b])]) for _, a, b in pairs]
    )
    return dict(zip([k for k, _, _ in pairs], model.predict(stacked).tolist(), strict=True))


@pytest.fixture(scope="module")
def pixels():
    return random_pixels(6)


def test_p_match_equals_the_uncached_model_within_1e_5_in_fp32(sharp_xdg, pixels):
    pairs = keyed_pairs()
    got = run(PairEngine(sharp_xdg, batch_size=3), pairs, MemoryImages(pixels))
    expected = uncached_p(sharp_xdg, pixels, pairs)
    assert got.keys() == expected.keys()
    assert max(abs(got[k] - expected[k]) for k in got) <= 1e-5
    assert len({round(p, 3) for p in expected.values()}) > 4  # a shifted score would show


def test_camera_tokens_equal_the_full_backbone_in_both_orders(sharp_xdg, pixels):
    engine = PairEngine(sharp_xdg, batch_size=8)
    images = torch.stack([to_tensor(pixels[f"{i:02d}.png"]) for i in range(3)])
    with torch.inference_mode():
        tokens = engine.role_tokens(images)
        stages = engine.camera_tokens(tokens, torch.tensor([0, 1]), torch.tensor([2, 0]))
        pairs = torch.stack([images[[0, 2]], images[[1, 0]]])
        expected = sharp_xdg.camera_tokens(pairs)
    for got, want in zip(stages, expected, strict=True):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("merged", [False, True])
def test_the_last_block_for_token_zero_only_equals_the_full_block(sharp_xdg, merged):
    model = PairEngine(sharp_xdg).model if merged else sharp_xdg
    block = model.da3.blocks[-1]
    x = torch.randn(3, 2 * 17, model.da3.config.embed_dim)
    _, positions = model.da3.rope_positions((4, 4), 2, x.device)
    queries = torch.tensor([0, 17])
    with torch.inference_mode():
        torch.testing.assert_close(
            block.forward_queries(x, positions, queries), block(x, positions)[:, queries]
        )


def test_lora_is_merged_in_the_engine_and_the_callers_model_is_untouched(sharp_xdg):
    engine = PairEngine(sharp_xdg, batch_size=1)
    names = {type(m).__name__ for m in engine.model.modules()}
    assert "LoRALinear" not in names
    assert "LoRALinear" in {type(m).__name__ for m in sharp_xdg.modules()}


def test_each_prefix_is_computed_once_per_image_with_an_ample_cache(sharp_xdg, pixels):
    engine = PairEngine(sharp_xdg, batch_size=2, cache_mem=1 << 30)
    run(engine, keyed_pairs(), MemoryImages(pixels))
    assert engine.cache.computed == 6 and engine.cache.evicted == 0
    assert len(engine.cache) == 0  # every entry dropped after its image's last pair


def test_results_are_identical_under_a_tiny_cache_bound(sharp_xdg, pixels):
    pairs = keyed_pairs()
    ample = run(PairEngine(sharp_xdg, batch_size=2), pairs, MemoryImages(pixels))
    tiny = PairEngine(sharp_xdg, batch_size=2, cache_mem=1)
    bounded = run(tiny, pairs, MemoryImages(pixels))
    assert tiny.cache.evicted > 0 and tiny.cache.peak_bytes == 0
    assert bounded.keys() == ample.keys()
    assert max(abs(bounded[k] - ample[k]) for k in ample) <= 1e-6


def test_scores_do_not_depend_on_the_batch_size(sharp_xdg, pixels):
    pairs = keyed_pairs()
    one = run(PairEngine(sharp_xdg, batch_size=1), pairs, MemoryImages(pixels))
    many = run(PairEngine(sharp_xdg, batch_size=5), pairs, MemoryImages(pixels))
    assert max(abs(one[k] - many[k]) for k in one) <= 1e-5


def test_images_decoded_from_a_folder_give_the_same_scores(sharp_xdg, image_folder, pixels):
    pairs = keyed_pairs()
    with FolderImages(image_folder, R, workers=2, lookahead=2) as images:
        from_folder = run(PairEngine(sharp_xdg, batch_size=2), pairs, images)
    in_memory = run(PairEngine(sharp_xdg, batch_size=2), pairs, MemoryImages(pixels))
    assert from_folder == pytest.approx(in_memory, abs=1e-6)


def test_an_unreadable_image_skips_only_its_pairs_with_the_reason(sharp_xdg, image_folder):
    (image_folder / "02.png").write_bytes(b"not an image")
    pairs = keyed_pairs()
    with FolderImages(image_folder, R) as images:
        outcomes = [o for b in PairEngine(sharp_xdg).score(pairs, images, True) for o in b]
    failed = {o.key for o in outcomes if o.error is not None}
    assert failed == {k for k, a, b in pairs if "02.png" in (a, b)}
    assert all("02.png" in o.error for o in outcomes if o.key in failed)
    assert all(o.p_match is not None for o in outcomes if o.key not in failed)


def test_the_automatic_batch_size_fits_memory_and_an_override_wins(sharp_xdg):
    cpu = torch.device("cpu")
    assert auto_batch_size(cpu, 17, 384, cache_mem=0) >= 1
    assert auto_batch_size(cpu, 10**9, 384, cache_mem=0) == 1  # never zero
    assert bytes_per_pair(1601, 768) > bytes_per_pair(257, 768)
    assert PairEngine(sharp_xdg, batch_size=7).batch_size_for(R) == 7


def test_uint8_and_float_images_give_the_same_role_tokens(sharp_xdg, pixels):
    engine = PairEngine(sharp_xdg)
    uint8 = torch.from_numpy(np.stack(list(pixels.values())[:2])).permute(0, 3, 1, 2)
    with torch.inference_mode():
        torch.testing.assert_close(engine.role_tokens(uint8), engine.role_tokens(uint8 / 255))


@pytest.mark.slow
def test_torch_compile_gives_the_same_scores(sharp_xdg, pixels):
    """``--compile`` (torch.compile with inductor), here on the CPU: same p(match) as eager."""
    pairs = keyed_pairs()
    eager = run(PairEngine(sharp_xdg, batch_size=4), pairs, MemoryImages(pixels))
    compiled = run(PairEngine(sharp_xdg, batch_size=4, compile=True), pairs, MemoryImages(pixels))
    assert compiled.keys() == eager.keys()
    assert max(abs(compiled[k] - eager[k]) for k in eager) <= 1e-5


def test_compile_left_to_auto_stays_eager_for_a_few_pairs_and_says_why(sharp_xdg, pixels):
    engine = PairEngine(sharp_xdg, batch_size=4, dtype="bf16", compile=None)
    scores = run(engine, keyed_pairs(), MemoryImages(pixels))
    assert len(scores) == len(PAIRS)
    if engine.amp == torch.bfloat16:
        assert engine.compile_state == (
            f"eager: {len(PAIRS)} pairs, fewer than the {COMPILE_MIN_PAIRS} that repay compiling"
        )
    assert PairEngine(sharp_xdg, compile=False).compile_state == "off"


def test_compile_auto_is_only_chosen_where_it_was_measured_to_pay(monkeypatch):
    cpu, many = torch.device("cpu"), COMPILE_MIN_PAIRS
    assert _compile_pays(cpu, torch.float32, many)[0] is False  # fp32: not measured to pay
    assert _compile_pays(torch.device("cuda"), torch.bfloat16, many)[0] is False
    assert _compile_pays(cpu, torch.bfloat16, many - 1)[0] is False
    monkeypatch.setenv("PATH", "")  # no C++ compiler to be found
    monkeypatch.delenv("CXX", raising=False)
    assert _compile_pays(cpu, torch.bfloat16, many) == (
        False,
        "no C++ compiler on the PATH (inductor needs one on the CPU)",
    )


@pytest.mark.slow
def test_a_failing_compile_falls_back_to_eager_with_a_warning(tmp_path):
    """A real inductor failure (its C++ compiler is /bin/false, a cold compile cache): the
    engine warns once, scores eagerly, and gives the eager scores."""
    env = dict(os.environ, CXX="/bin/false", TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"))
    env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).parents[1]), *sys.path])
    result = subprocess.run(
        [sys.executable, "-m", "helpers.compile_fallback"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "fell back: eager: torch.compile failed" in result.stdout
