"""Where a training process stands in a ``torchrun`` launch (PyTorch DDP): rank, local rank,
world size from the environment, the device and the process group."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from ..errors import InputError


@dataclass(frozen=True)
class DistributedContext:
    """Where this process stands in a ``torchrun`` launch; world size 1 = a single process.

    ``owns_group``: this run initialised the process group (and destroys it at the end).
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def env_int(name: str, default: int) -> int:
    value = os.environ.get(name, "")
    if value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise InputError(None, f"environment variable {name}={value!r} is not an integer") from None


def distributed_env() -> tuple[int, int, int]:
    """(rank, local rank, world size) from ``RANK`` / ``LOCAL_RANK`` / ``WORLD_SIZE`` (set by
    ``torchrun``); (0, 0, 1) without them."""
    return env_int("RANK", 0), env_int("LOCAL_RANK", 0), env_int("WORLD_SIZE", 1)


def setup_device(device: str | torch.device | None) -> tuple[torch.device, DistributedContext]:
    """The training device, and the process group when ``WORLD_SIZE`` > 1 (NCCL on CUDA with
    device ``cuda:LOCAL_RANK``, gloo on CPU). An already initialised group is used as it is."""
    rank, local_rank, world = distributed_env()
    if world <= 1 and not (dist.is_available() and dist.is_initialized()):
        dev = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        return dev, DistributedContext()
    if not dist.is_available():
        raise InputError(None, f"WORLD_SIZE={world} but this torch build has no torch.distributed")
    if device is None:
        dev = torch.device("cuda", local_rank) if torch.cuda.is_available() else torch.device("cpu")
    else:
        dev = torch.device(device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", local_rank)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        if dev.type == "cuda":
            dist.init_process_group("nccl", device_id=dev)
        else:
            dist.init_process_group("gloo")
        owns = True
    ctx = DistributedContext(dist.get_rank(), local_rank, dist.get_world_size(), owns)
    return dev, ctx


def barrier(ctx: DistributedContext, device: torch.device) -> None:
    if not ctx.enabled:
        return
    if device.type == "cuda":
        dist.barrier(device_ids=[device.index])
    else:
        dist.barrier()
