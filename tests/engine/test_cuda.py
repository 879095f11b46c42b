"""The CUDA-only paths, skipped without a GPU (``benchmarks/device_check.sh`` runs them):
bf16 and fp16, TF32, SDPA's fused kernels, pinned uploads, torch.compile, NCCL."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from conftest import keyed_pairs, random_pixels, run

from xdg_filter.engine import MemoryImages, PairEngine

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


def score_all(engine: PairEngine, pixels) -> dict:
    return run(engine, keyed_pairs(), MemoryImages(pixels))


@pytest.fixture(scope="module")
def pixels():
    return random_pixels(6)


@pytest.fixture(scope="module")
def cuda_xdg(sharp_xdg):
    import copy

    return copy.deepcopy(sharp_xdg).to("cuda")


@pytest.fixture(scope="module")
def fp32_on_cuda(cuda_xdg, pixels):
    return score_all(PairEngine(cuda_xdg, dtype="fp32", batch_size=3), pixels)


def test_fp32_on_cuda_equals_fp32_on_the_cpu(sharp_xdg, fp32_on_cuda, pixels):
    cpu = score_all(PairEngine(sharp_xdg, dtype="fp32", batch_size=3), pixels)
    assert max(abs(cpu[k] - fp32_on_cuda[k]) for k in cpu) <= 1e-4


@pytest.mark.parametrize("dtype", ["bf16", "fp16"])
def test_reduced_precision_on_cuda_is_close_to_fp32(cuda_xdg, fp32_on_cuda, pixels, dtype):
    got = score_all(PairEngine(cuda_xdg, dtype=dtype, batch_size=3), pixels)
    assert max(abs(got[k] - fp32_on_cuda[k]) for k in got) <= 0.02


def test_auto_is_bf16_from_ampere_and_fp16_before(cuda_xdg):
    major, _ = torch.cuda.get_device_capability()
    expected = torch.bfloat16 if major >= 8 else torch.float16
    assert PairEngine(cuda_xdg, dtype="auto").dtype == expected


def test_reduced_precision_turns_tf32_on_and_fp32_leaves_it(cuda_xdg):
    before = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("highest")
        PairEngine(cuda_xdg, dtype="fp32")
        assert torch.get_float32_matmul_precision() == "highest"
        PairEngine(cuda_xdg, dtype="bf16")
        assert torch.get_float32_matmul_precision() == "high"
    finally:
        torch.set_float32_matmul_precision(before)


def test_bf16_attention_runs_on_a_fused_sdpa_kernel(cuda_xdg, fp32_on_cuda, pixels):
    """Flash (or memory-efficient) attention only: the math fallback is refused here."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    backends = [SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION]
    with sdpa_kernel(backends):
        got = score_all(PairEngine(cuda_xdg, dtype="bf16", batch_size=3), pixels)
    assert max(abs(got[k] - fp32_on_cuda[k]) for k in got) <= 0.02


def test_uploads_go_through_pinned_host_memory(cuda_xdg, pixels):
    engine = PairEngine(cuda_xdg, dtype="bf16")
    batch = [pixels["00.png"], pixels["01.png"]]
    assert engine._host_batch(batch).is_pinned()
    uploaded = engine._upload(batch)
    assert uploaded.device.type == "cuda"
    assert torch.equal(uploaded.cpu().permute(0, 2, 3, 1), torch.from_numpy(np.stack(batch)))


def test_torch_compile_on_cuda_gives_the_eager_scores(cuda_xdg, pixels):
    eager = score_all(PairEngine(cuda_xdg, dtype="bf16", batch_size=4), pixels)
    compiled = score_all(PairEngine(cuda_xdg, dtype="bf16", batch_size=4, compile=True), pixels)
    assert max(abs(eager[k] - compiled[k]) for k in eager) <= 5e-3


def test_nccl_all_reduce_over_every_local_gpu(tmp_path):
    script = tmp_path / "all_reduce.py"
    script.write_text(
        textwrap.dedent(
            """
            import os, torch, torch.distributed as dist
            local = int(os.environ["LOCAL_RANK"])
            torch.cuda.set_device(local)
            dist.init_process_group("nccl")
            x = torch.ones(1, device="cuda")
            dist.all_reduce(x)
            assert x.item() == dist.get_world_size(), x
            dist.destroy_process_group()
            print("ok", local)
            """
        )
    )
    gpus = torch.cuda.device_count()
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        + ["--nproc-per-node", str(gpus), str(script)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("ok") == gpus
