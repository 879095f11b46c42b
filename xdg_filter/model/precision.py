"""Which precision XDG runs in: the ``--dtype`` names, and what 'auto' means on this machine.

'auto' is bf16 where bf16 matrix products are native and fast: CUDA from Ampere on (fp16
before it, as the reference's ``resolve_autocast_dtype``), and a CPU with AMX-BF16 or
AVX512-BF16 (Intel Sapphire Rapids and later, AMD Zen 4 and later), where oneDNN runs bf16
GEMMs several times faster than fp32. Elsewhere it is fp32: without those instructions bf16
is emulated and slower than fp32. The accuracy that allows this is measured in the README
("bf16 on the CPU").
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

_DTYPES = {
    "fp32": torch.float32,
    "float32": torch.float32,
    "bf16": torch.bfloat16,
    "bfloat16": torch.bfloat16,
    "fp16": torch.float16,
    "float16": torch.float16,
}
# /proc/cpuinfo flags of native bf16 dot products (Linux names).
CPU_BF16_FLAGS = ("amx_bf16", "avx512_bf16")
PRECISION_NAMES = {torch.float32: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}


def cpu_flags(cpuinfo: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU feature flags the kernel reports (empty where there is no /proc/cpuinfo)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


@functools.cache
def cpu_has_native_bf16() -> bool:
    """True when this CPU has AMX-BF16 or AVX512-BF16 and torch's oneDNN can use bf16."""
    if not torch.backends.mkldnn.is_available():
        return False
    return any(flag in cpu_flags() for flag in CPU_BF16_FLAGS)


def resolve_dtype(device: torch.device, dtype: str | torch.dtype = "auto") -> torch.dtype:
    """The dtype XDG computes in on ``device``: 'auto' as the module docstring says, an
    explicit name or torch dtype as given (ValueError for an unknown one)."""
    if isinstance(dtype, torch.dtype):
        if dtype not in PRECISION_NAMES:
            raise ValueError(f"unsupported dtype {dtype}: use fp32, bf16 or fp16")
        return dtype
    if dtype == "auto":
        if device.type == "cuda":
            major, _ = torch.cuda.get_device_capability(device)
            return torch.bfloat16 if major >= 8 else torch.float16
        return torch.bfloat16 if cpu_has_native_bf16() else torch.float32
    if dtype not in _DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}: use auto, fp32, bf16 or fp16")
    return _DTYPES[dtype]


def autocast_dtype(device: torch.device, dtype: str | torch.dtype = "auto") -> torch.dtype | None:
    """``resolve_dtype``, or None for plain fp32 (what ``torch.autocast`` wants to be off)."""
    resolved = resolve_dtype(device, dtype)
    return None if resolved == torch.float32 else resolved


def precision_name(dtype: torch.dtype | None) -> str:
    """'fp32', 'bf16' or 'fp16' (None is fp32)."""
    return PRECISION_NAMES[torch.float32 if dtype is None else dtype]
