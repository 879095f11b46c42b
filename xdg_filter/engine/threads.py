"""CPU threads: compute threads from the cores this process may use, decoding kept out of the way.

torch's default intra-op thread count is the machine's core count, which inside a container or
a ``taskset``/cgroup limit is more than the cores the process actually gets: the extra OpenMP
threads then time-slice against each other and every GEMM waits for its slowest thread.
``available_cores`` counts the CPU affinity mask, capped by a cgroup v2 CPU quota.

The image decoding threads run at a lower scheduling priority (``nice`` + 10 per thread, Linux),
so they fill the cores' idle moments instead of preempting a compute thread in the middle of a
GEMM; a decoded image is needed only once per image, seconds ahead of its first pair.
"""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import torch

DECODE_NICENESS = 10


def available_cores() -> int:
    """The cores this process may run on: its affinity mask, within any cgroup CPU quota."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    quota = _cgroup_cpu_quota()
    return max(1, min(cores, quota) if quota else cores)


def _cgroup_cpu_quota(path: str | Path = "/sys/fs/cgroup/cpu.max") -> int | None:
    """ceil(quota / period) from cgroup v2 ``cpu.max`` ("max 100000" means no quota)."""
    try:
        quota, period = Path(path).read_text().split()[:2]
    except (OSError, ValueError):
        return None
    if quota == "max":
        return None
    return max(1, math.ceil(int(quota) / int(period)))


def set_compute_threads() -> int:
    """Lower torch's intra-op threads to ``available_cores()`` where they exceed it (never
    raise them), unless ``OMP_NUM_THREADS`` chose them; returns the count in use."""
    if "OMP_NUM_THREADS" not in os.environ and torch.get_num_threads() > available_cores():
        torch.set_num_threads(available_cores())
    return torch.get_num_threads()


def lower_thread_priority(niceness: int = DECODE_NICENESS) -> None:
    """Lower the calling thread's priority (a ThreadPoolExecutor initializer); no-op where the
    OS has no per-thread niceness."""
    try:
        thread = threading.get_native_id()
        current = os.getpriority(os.PRIO_PROCESS, thread)
        os.setpriority(os.PRIO_PROCESS, thread, max(current, niceness))  # never raise it
    except (AttributeError, OSError):
        pass
