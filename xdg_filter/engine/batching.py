"""Memory sizing: the prefix-cache budget and the pairs per forward pass, from free memory.

A pair runs as 2 two-view groups (both orders), so its activations are 4 views of (N, C) fp32
tokens per block; the peak inside a block holds about 16 such tensors (input, norm, q/k/v,
attention output, residual, the 4C-wide MLP hidden, autocast copies), which is what
``bytes_per_pair`` counts: 4 * 16 * N * C * 4 bytes, 315 MB for DA3-Base at 560 x 560.
"""

from __future__ import annotations

import os

import torch

GIB = 1 << 30
ACTIVATION_COPIES = 16
# On the CPU a batch only amortises per-call overhead (the GEMMs are already large at one pair
# x 2 orders), while memory grows linearly; 4 gave 2.2x over the one-pair naive path for
# DA3-Small and DA3-Base at 224 on 2 shared cores (benchmarks/bench_xdg.py). Larger sizes were
# not measured.
CPU_MAX_BATCH = 4
CUDA_MAX_BATCH = 64  # beyond this a DA3-Base forward saturates an H100; only latency grows


def free_memory_bytes(device: torch.device) -> int:
    """Memory available for new tensors on ``device`` now."""
    if device.type == "cuda":
        free, _total = torch.cuda.mem_get_info(device)
        return int(free)
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def default_cache_mem(device: torch.device) -> int:
    """A quarter of the free memory, at most 8 GiB on the CPU: a locality-ordered schedule
    needs only its open images (about the pair graph's bandwidth), 10 MB each for DA3-Base at
    560, so more buys nothing but eviction-free random graphs."""
    quarter = free_memory_bytes(device) // 4
    return quarter if device.type == "cuda" else min(quarter, 8 * GIB)


def bytes_per_pair(tokens: int, dim: int) -> int:
    """Peak activation bytes of one pair (both orders) inside a block, fp32."""
    return 4 * ACTIVATION_COPIES * tokens * dim * 4


def auto_batch_size(device: torch.device, tokens: int, dim: int, cache_mem: int) -> int:
    """Pairs per forward pass: what half the memory left beside the cache budget holds."""
    spare = max(0, free_memory_bytes(device) - cache_mem) // 2
    limit = CUDA_MAX_BATCH if device.type == "cuda" else CPU_MAX_BATCH
    return max(1, min(limit, spare // bytes_per_pair(tokens, dim)))
