"""Multi-process training through torchrun: the few collective calls the loop needs.

``torchrun --nproc_per_node N -m xdg_filter train ...`` sets WORLD_SIZE, RANK and LOCAL_RANK;
with WORLD_SIZE > 1 the loop joins a process group (NCCL on CUDA, gloo on CPU), wraps the model
in DistributedDataParallel, gives each process every N-th pair of each planned batch, and lets
only rank 0 write files. Without torchrun every function here is a no-op.
"""

from __future__ import annotations

import torch
import torch.distributed as dist

from xdg_filter.launch import Processes, from_environment

__all__ = ["Processes", "barrier", "from_environment", "setup", "teardown"]


def setup(processes: Processes, device: torch.device) -> torch.device:
    """Join the process group; on CUDA each process takes GPU LOCAL_RANK. Returns its device."""
    if not processes.distributed:
        return device
    if device.type == "cuda":
        device = torch.device("cuda", processes.local_rank)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return device


def teardown(processes: Processes) -> None:
    if processes.distributed and dist.is_initialized():
        dist.destroy_process_group()


def barrier(processes: Processes) -> None:
    if processes.distributed:
        dist.barrier()


def gather(processes: Processes, value: object) -> list[object]:
    """Every process's ``value``, in rank order (a list of one without torchrun)."""
    if not processes.distributed:
        return [value]
    values: list[object] = [None] * processes.world_size
    dist.all_gather_object(values, value)
    return values


def mean(processes: Processes, value: float) -> float:
    """The mean of a float over processes (for the logged loss)."""
    if not processes.distributed:
        return value
    return sum(gather(processes, value)) / processes.world_size
