"""Process-group setup for single-process and ``torchrun`` runs.

Under torchrun (``WORLD_SIZE`` > 1 in the environment) the process group is created
with NCCL when CUDA is available and gloo otherwise; each rank uses one GPU
(``cuda:LOCAL_RANK``, or its only visible one) or the CPU. Without torchrun everything degrades to one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """rank / world_size / local_rank of this process and the device it trains on."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Rank 0, the only process that writes files."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def cuda_index(requested: int | None, local_rank: int, world_size: int, visible: int) -> int:
    """The CUDA ordinal this process trains on.

    Args:
        requested: the index of ``--device cuda:N`` (None for a bare "cuda" or the default).
        local_rank, world_size: torchrun's LOCAL_RANK and WORLD_SIZE.
        visible: ``torch.cuda.device_count()`` (what CUDA_VISIBLE_DEVICES leaves this process).

    One GPU per process under torchrun: ``LOCAL_RANK`` among the visible devices, or the only
    visible one when the launcher gives each process its own CUDA_VISIBLE_DEVICES (where
    ``cuda:LOCAL_RANK`` does not exist). An explicit index would put every rank on one GPU,
    so it is refused there.

    Raises:
        ValueError with one line saying what to do.
    """
    if world_size > 1 and requested is not None:
        raise ValueError(f"--device cuda:{requested} under torchrun would put every process on one "
                         "GPU: give --device cuda (each process takes cuda:LOCAL_RANK) and choose "
                         "the GPUs with CUDA_VISIBLE_DEVICES")
    if visible == 0:
        raise ValueError("CUDA was asked for, but no CUDA device is available here")
    if requested is not None:
        if requested >= visible:
            raise ValueError(f"--device cuda:{requested}: only {visible} CUDA device(s) visible")
        return requested
    if local_rank < visible:
        return local_rank
    if visible == 1:
        return 0
    raise ValueError(f"LOCAL_RANK {local_rank} but {visible} CUDA device(s) visible: give each process "
                     "one GPU (CUDA_VISIBLE_DEVICES) or start at most that many processes per node")


def _attempt_store(world: int) -> tuple[dist.Store, int, int]:
    """torchrun's store with a prefix of its own for this attempt of the job: (store, rank,
    world size).

    After a restart (``--max-restarts``) the workers reuse the agent's store, whose keys still
    hold the addresses the killed attempt's processes published; gloo may read those and fail
    to connect ("Connection refused"). Every process counts itself in once; the count tells
    which attempt it belongs to, so each attempt's keys are new. (This assumes every process
    of an earlier attempt got this far, as all do that trained.)
    """
    store, rank, world = next(dist.rendezvous("env://"))
    attempt = (store.add("xmfnet/processes", 1) - 1) // world
    return dist.PrefixStore(f"xmfnet/attempt{attempt}", store), rank, world


def init_distributed(device: str | torch.device | None = None) -> DistContext:
    """Read the torchrun environment and create the process group if needed.

    Args:
        device: force a device ("cpu", "cuda", "cuda:1"); default: CUDA if available, else
            CPU. CUDA means one GPU per process (:func:`cuda_index`).

    Returns:
        :class:`DistContext`. Safe to call again once the group exists.
    Raises:
        ValueError (one line) for a device this process cannot use, or WORLD_SIZE > 1
        without a launcher's rendezvous address.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device) if device is not None else torch.device(
        "cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda":
        visible = torch.cuda.device_count() if torch.cuda.is_available() else 0
        dev = torch.device("cuda", cuda_index(dev.index, local, world, visible))
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        missing = [k for k in ("MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
        if missing:
            raise ValueError(f"WORLD_SIZE={world} is set but {' and '.join(missing)} is not: start "
                             "the processes with torchrun, or unset WORLD_SIZE and RANK")
        backend = "nccl" if dev.type == "cuda" else "gloo"
        if os.environ.get("TORCHELASTIC_USE_AGENT_STORE", "").lower() == "true":
            store, rank, world = _attempt_store(world)
            dist.init_process_group(backend, store=store, rank=rank, world_size=world)
        else:
            dist.init_process_group(backend)
    if dist.is_initialized():
        rank, world = dist.get_rank(), dist.get_world_size()
    return DistContext(rank=rank, world_size=world, local_rank=local, device=dev)


def shutdown_distributed() -> None:
    """Destroy the process group if this process created one."""
    if dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


def all_reduce_sum(values: dict[str, float], ctx: DistContext) -> dict[str, float]:
    """Sum of scalar metrics over ranks (identity when not distributed); every rank must pass
    the same keys."""
    if not ctx.distributed or not values:
        return dict(values)
    keys = sorted(values)
    backend_device = ctx.device if dist.get_backend() == "nccl" else torch.device("cpu")
    buf = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=backend_device)
    dist.all_reduce(buf)
    return dict(zip(keys, buf.tolist()))


def broadcast_object(obj, ctx: DistContext):
    """Rank 0's ``obj`` (any picklable value) on every rank; ``obj`` itself when not
    distributed. Other ranks' arguments are ignored: only rank 0 needs to compute it, which is
    how a decision that depends on rank 0's node-local disk reaches every node."""
    if not ctx.distributed:
        return obj
    box = [obj if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0, device=ctx.device if dist.get_backend() == "nccl" else None)
    return box[0]


def broadcast_buffers(module: torch.nn.Module, ctx: DistContext) -> None:
    """Copy rank 0's buffers (BatchNorm running statistics) into every rank's ``module``.

    DDP broadcasts buffers only at the start of each training forward, so after the last step
    of an epoch every rank holds the statistics of its own batches; evaluating with them
    would not be evaluating rank 0's model, the one checkpoints save.
    """
    if ctx.distributed:
        for buf in module.buffers():
            dist.broadcast(buf, src=0)


def gather_lists(items: list, ctx: DistContext) -> list:
    """The concatenation over ranks of every rank's list of picklable items, in rank order,
    on every rank (the list itself when not distributed)."""
    if not ctx.distributed:
        return list(items)
    parts: list[list] = [[] for _ in range(ctx.world_size)]
    dist.all_gather_object(parts, list(items))
    return [x for part in parts for x in part]
