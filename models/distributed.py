"""One process or many (torchrun): rank, world size, device, and the few collectives training
needs. Launched with ``torchrun`` (RANK / WORLD_SIZE in the environment) training runs
DistributedDataParallel, gloo on CPU and nccl on CUDA; alone, every call here is a no-op."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def device_kind(device: str) -> str:
    """``auto`` -> cuda if available, else cpu; anything else as given."""
    import torch

    if device != "auto":
        return device
    return "cuda" if torch.cuda.is_available() else "cpu"


def init_distributed(kind: str) -> Dist:
    """Initialise torch.distributed when launched by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if kind == "cuda" else "gloo")
    return Dist(rank=rank, world=world, local_rank=local, enabled=True)


def pick_device(device: str, local_rank: int):
    import torch

    kind = device_kind(device)
    if kind == "cuda":
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    return torch.device(kind)


def gather(d: Dist, obj: Any) -> list[Any]:
    """Every rank's ``obj``, in rank order (a collective: every rank calls it)."""
    if not d.enabled:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out


def broadcast(d: Dist, values: list[Any]) -> list[Any]:
    """Rank 0's ``values`` on every rank (a collective)."""
    if d.enabled:
        import torch.distributed as dist

        dist.broadcast_object_list(values, src=0)
    return values


def barrier(d: Dist) -> None:
    if d.enabled:
        import torch.distributed as dist

        dist.barrier()


def wrap(model, d: Dist, device):
    """The module the training step calls: DDP around ``model`` when distributed."""
    if not d.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(model, device_ids=[device.index] if device.type == "cuda" else None)


def shutdown() -> None:
    """Destroy the process group, if torchrun started one."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()
