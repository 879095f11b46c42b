"""The engine's bf16 path (one code path for the CPU and CUDA): matmul weights cast once, GEMMs
and attention in bf16, residual stream, cache and head in fp32; and the CPU thread and progress
settings around it."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
import torch
from conftest import keyed_pairs, random_pixels, run
from torch import nn

from xdg_filter.engine import MemoryImages, PairEngine
from xdg_filter.engine.threads import available_cores, lower_thread_priority, set_compute_threads
from xdg_filter.model.precision import cpu_has_native_bf16, precision_name, resolve_dtype
from xdg_filter.scorers.xdg import PairProgress


def score_all(engine: PairEngine, pixels) -> dict:
    return run(engine, keyed_pairs(), MemoryImages(pixels))


@pytest.fixture(scope="module")
def pixels():
    return random_pixels(6)


def test_bf16_casts_the_matmul_weights_once_and_keeps_norms_and_head_in_fp32(sharp_xdg):
    engine = PairEngine(sharp_xdg, dtype="bf16")
    matmuls = [m for m in engine.da3.modules() if isinstance(m, (nn.Linear, nn.Conv2d))]
    assert {p.dtype for m in matmuls for p in m.parameters()} == {torch.bfloat16}
    norms = [m for m in engine.da3.modules() if isinstance(m, nn.LayerNorm)]
    assert {p.dtype for m in norms for p in m.parameters()} == {torch.float32}
    head = [*engine.model.raw_agg_mlp.parameters(), *engine.model.classifier.parameters()]
    assert {p.dtype for p in head} == {torch.float32}
    assert engine.amp is torch.bfloat16  # autocast then casts activations only
    assert {p.dtype for p in sharp_xdg.parameters()} == {torch.float32}  # the caller's model


@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
def test_the_residual_stream_and_the_cache_stay_fp32(sharp_xdg, pixels, dtype):
    engine = PairEngine(sharp_xdg, dtype=dtype, batch_size=8)
    image = torch.from_numpy(pixels["00.png"]).permute(2, 0, 1)[None]
    with torch.inference_mode(), engine._autocast():
        tokens = engine.role_tokens(image)
        stages = engine.camera_tokens(tokens, torch.tensor([0]), torch.tensor([0]))
    assert tokens.dtype == torch.float32
    assert {stage.dtype for stage in stages} == {torch.float32}


def test_bf16_p_match_is_close_to_fp32(sharp_xdg, pixels):
    fp32 = score_all(PairEngine(sharp_xdg, dtype="fp32", batch_size=3), pixels)
    bf16 = score_all(PairEngine(sharp_xdg, dtype="bf16", batch_size=3), pixels)
    assert bf16.keys() == fp32.keys()
    assert max(abs(bf16[k] - fp32[k]) for k in fp32) <= 5e-3  # bf16 rounding, not 1e-5
    assert len({round(p, 3) for p in bf16.values()}) > 4  # still tells the pairs apart


def test_the_accuracy_benchmarks_fp32_parts_really_run_in_fp32(sharp_xdg, pixels):
    """benchmarks/bf16_accuracy.py splits the bf16 error by parts: with every part back in fp32
    it must give fp32's p, and with only the weights rounded, neither fp32's nor bf16's."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bf16_accuracy.py"
    spec = importlib.util.spec_from_file_location("bf16_accuracy", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    depth = sharp_xdg.da3.config.depth
    fp32 = score_all(PairEngine(sharp_xdg, dtype="fp32", batch_size=3), pixels)
    bf16 = score_all(PairEngine(sharp_xdg, dtype="bf16", batch_size=3), pixels)
    every_part = bench.Fp32PartsEngine(
        sharp_xdg, blocks=range(depth), embed=True, attention=True, batch_size=3
    )
    attention = bench.Fp32PartsEngine(sharp_xdg, attention=True, batch_size=3)
    parts = {name: score_all(e, pixels) for name, e in (("all", every_part), ("attn", attention))}
    rounded = score_all(bench.bf16_rounded_weights_engine(sharp_xdg), pixels)

    def gap(a, b):
        return max(abs(a[k] - b[k]) for k in fp32)

    assert gap(parts["all"], fp32) <= 1e-5
    # So the first check could tell: bf16 lies well beyond its 1e-5 (1.0e-4 or more on an AMX
    # CPU, 8.2e-5 on an AVX512F-only one, whose bf16 is emulated).
    assert gap(bf16, fp32) > 4e-5
    assert min(gap(parts["attn"], bf16), gap(parts["attn"], fp32)) > 0
    assert min(gap(rounded, fp32), gap(rounded, bf16)) > 0


def test_auto_runs_bf16_exactly_where_the_cpu_has_native_bf16(sharp_xdg):
    engine = PairEngine(sharp_xdg, dtype="auto")
    expected = torch.bfloat16 if cpu_has_native_bf16() else torch.float32
    assert engine.dtype == expected == resolve_dtype(torch.device("cpu"), "auto")
    assert precision_name(None) == "fp32" and precision_name(torch.bfloat16) == "bf16"


def test_compute_threads_never_exceed_the_cores_this_process_may_use():
    assert 1 <= available_cores() <= len(os.sched_getaffinity(0))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(available_cores() + 3)
        assert set_compute_threads() == (
            available_cores() + 3 if "OMP_NUM_THREADS" in os.environ else available_cores()
        )
        torch.set_num_threads(1)
        assert set_compute_threads() == 1  # a lower choice is kept
    finally:
        torch.set_num_threads(before)


def test_a_decode_thread_lowers_only_its_own_priority():
    import threading

    seen = {}
    main_before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def worker():
        lower_thread_priority(10)
        seen["thread"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert seen["thread"] >= max(10, main_before)
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == main_before


def test_progress_off_a_terminal_prints_pairs_per_second_and_the_eta(capsys):
    progress = PairProgress(total=10, every=0.0)
    progress.update(4)
    progress.close()
    line = capsys.readouterr().err
    assert line.startswith("xdg: 4/10 pairs, ") and "pairs/s, ETA " in line
    assert progress.rate() > 0
