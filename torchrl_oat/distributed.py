"""Data-parallel runs under ``torchrun``: the process group from torchrun's environment, this process's rank, and
the few collectives the fit loop needs (per-rank seeds, a shared stop decision, rank 0's view of every rank).

A recipe calls :func:`init` once; started by ``torchrun --nproc-per-node N`` (or multi-node with torchrun's
usual flags) it joins the process group (``gloo`` on the CPU, ``nccl`` on CUDA), and started as a plain process
it does nothing: every helper then answers as rank 0 of a world of 1, so single-process code runs unchanged.
:func:`torchrl_oat.training.fit` wraps the model in ``DistributedDataParallel`` whenever the world has more
than one rank; only rank 0 (:func:`is_main`) writes checkpoints, logs and results.

Examples:
    >>> init("cpu")  # no torchrun environment: a world of one
    device(type='cpu')
    >>> rank(), world_size(), is_main()
    (0, 1, True)
    >>> local_batch(256)  # each rank's share of a global batch
    256
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.distributed as dist

from torchrl_oat.device import resolve_device


def active() -> bool:
    """Whether this process belongs to a process group of more than one rank."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's global rank (0 outside a process group)."""
    return dist.get_rank() if active() else 0


def world_size() -> int:
    """The number of ranks (1 outside a process group)."""
    return dist.get_world_size() if active() else 1


def is_main() -> bool:
    """Rank 0: the one process that writes files and prints results."""
    return rank() == 0


def init(device: str | torch.device = "cpu") -> torch.device:
    """Join torchrun's process group if this process was started by torchrun (``WORLD_SIZE`` > 1 in the
    environment); returns the device this rank trains on (``cuda`` becomes ``cuda:LOCAL_RANK``).

    Raises ``ValueError`` for a device this machine lacks, as :func:`~torchrl_oat.device.resolve_device`.
    """
    device = resolve_device(device)
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return device
    if device.type == "cuda" and device.index is None:
        device = resolve_device(f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if device.type == "cuda":
        dist.init_process_group("nccl", device_id=device)
    else:
        dist.init_process_group("gloo")
    return device


def barrier() -> None:
    """Wait for every rank (a no-op in a world of one)."""
    if active():
        dist.barrier()


def shutdown() -> None:
    """Leave the process group (a no-op outside one)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def local_batch(batch_size: int) -> int:
    """This rank's share of a global ``batch_size`` (the same global batch whatever the world size)."""
    if batch_size % world_size():
        raise ValueError(f"batch size {batch_size} does not split over {world_size()} ranks; pick a world size "
                         f"that divides it")
    return batch_size // world_size()


def seed_ranks() -> None:
    """Give every rank its own, reproducible stream: a base drawn from the (identically seeded) global
    generator, plus the rank. A no-op in a world of one, so a single process keeps its stream."""
    if active():
        base = int(torch.randint(2**62, ()).item())
        torch.manual_seed(base + rank())


def any_rank(flag: bool) -> bool:
    """Whether ``flag`` holds on some rank (so that every rank takes the same branch)."""
    if not active():
        return flag
    value = torch.tensor([float(flag)])
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())


def mean_over_ranks(figures: dict[str, float]) -> dict[str, float]:
    """The mean over ranks of each figure (every rank passes the same names)."""
    if not active() or not figures:
        return figures
    values = torch.tensor(list(figures.values()), dtype=torch.float64)
    dist.all_reduce(values)
    return dict(zip(figures, (values / world_size()).tolist(), strict=True))


def gather(obj: Any) -> list[Any]:
    """``obj`` of every rank, in rank order (``[obj]`` in a world of one)."""
    if not active():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


__all__ = ["active", "any_rank", "barrier", "gather", "init", "is_main", "local_batch", "mean_over_ranks",
           "rank", "seed_ranks", "shutdown", "world_size"]
