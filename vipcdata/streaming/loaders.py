"""The loader factory: :func:`make_loader` turns a :class:`vipcdata.streaming.stream.ShardStream`
or a :class:`vipcdata.streaming.hdf5_dataset.HDF5Pairs` into a DataLoader of contract batches
(:class:`PairLoader`), its workers sending the transport form through shared memory slots
(:mod:`vipcdata.streaming.transport`) where /dev/shm has room for them.
"""

from __future__ import annotations

import functools

import torch
from torch.utils.data import DataLoader

from ..storage.errors import SampleError, ShardError
from .collate import collate_pairs, transport_fields
from .contract import to_float
from .realism.fused import PairRealism
from .shardlist import dist_info
from .stream import ShardStream, StreamConfig, warn
from .transport import (
    SlotArena,
    hold,
    layout_bytes,
    local_processes,
    shared_memory_budget,
    shared_memory_free,
)


class PairLoader:
    """A DataLoader whose workers send uint8 images and packed silhouettes (~4x less through
    shared memory) and whose batches are converted to the contract in the consuming process, on
    ``device`` if given. Iterate it like a DataLoader; ``dataset`` is the dataset given to
    :func:`make_loader`, and ``set_epoch`` reaches the (persistent) workers.
    """

    def __init__(self, loader: DataLoader, dataset, device=None):
        self.loader, self.dataset, self.device = loader, dataset, device

    @property
    def sampler(self):
        return self.loader.sampler

    def __len__(self) -> int:
        return len(self.loader)

    @property
    def start_step(self) -> int:
        """Batches of the epoch this loader skips by itself (a stream resumed with
        ``set_epoch(epoch, step)``); 0 for map-style datasets, whose consumers skip."""
        return self.dataset.start_step if isinstance(self.dataset, ShardStream) else 0

    def set_epoch(self, epoch: int, step: int = 0) -> None:
        """Set the epoch (and, for streams, the resume step) of the dataset and sampler."""
        if isinstance(self.dataset, ShardStream):
            self.dataset.set_epoch(epoch, step)
            return
        for obj in (self.dataset, self.loader.sampler):
            if hasattr(obj, "set_epoch"):
                obj.set_epoch(epoch)

    def drain_skipped(self) -> list[dict]:
        """Shards the stream skipped since the last call (:meth:`ShardStream.drain_skipped`;
        empty for map-style datasets)."""
        drain = getattr(self.dataset, "drain_skipped", None)
        return drain() if drain is not None else []

    def __iter__(self):
        non_blocking = self.device is not None and torch.device(self.device).type == "cuda"
        arena = getattr(self.loader.dataset, "arena", None)
        try:
            for batch in self.loader:
                yield to_float(batch, self.device, non_blocking, arena)
        except (ShardError, SampleError) as e:
            # A worker's error comes back with its traceback in the message: keep its own line.
            raise type(e)(worker_message(e)) from None


def worker_message(error: BaseException) -> str:
    """The original message of an exception a DataLoader worker raised (torch re-raises it in
    the main process with the worker's traceback as its message)."""
    text = str(error)
    if "Original Traceback" not in text:
        return text
    last = [line for line in text.splitlines() if line.strip()][-1]
    head, sep, rest = last.partition(": ")
    name = type(error).__name__
    return rest if sep and (head == name or head.endswith("." + name)) else last


def transport_arena(config: StreamConfig, num_workers: int, prefetch_factor: int = 2,
                    gt_points: int = 2048, allocate: bool = True) -> SlotArena:
    """Slots for the uint8 batches of ``num_workers`` workers: each worker can have
    ``prefetch_factor`` batches queued, one being read and one being written. Sized for
    ``config``'s batches with GTs of ``gt_points`` (when ``gt_points`` is not set) and
    224 px images (when ``image_size`` is 0); larger batches take the slower path. With
    ``allocate=False`` nothing is allocated yet (see :meth:`SlotArena.allocate`)."""
    p = config.pairs
    size = p.image_size or 224
    fields = transport_fields(config.batch_size, p.points, p.gt_points or gt_points, size, size,
                              stored_points=p.stored_partial_points)
    return SlotArena(num_workers, prefetch_factor + 2, layout_bytes(fields), allocate=allocate)


def make_loader(dataset, batch_size: int | None = None, num_workers: int = 2, shuffle: bool = True,
                seed: int = 0, drop_last: bool = True, device=None, shared_slots: bool = True,
                **kwargs) -> PairLoader:
    """A loader of contract batches for a :class:`ShardStream` (batching is the stream's own)
    or an :class:`vipcdata.streaming.hdf5_dataset.HDF5Pairs` (a DistributedSampler under torch.distributed, else a seeded
    shuffle).

    Workers send uint8 images and packed silhouettes unless the stream runs batch transforms
    other than image realism;
    :class:`PairLoader` converts them (on ``device`` when given, e.g. ``"cuda"``). Workers are
    persistent by default. With ``shared_slots`` (and persistent workers), a stream's workers
    write their batches into shared memory slots made here (:func:`transport_arena`:
    (prefetch_factor + 2) x num_workers batches, ~6.6 MB each at batch 32 with 224 px images),
    when /dev/shm holds those of every loader of this process times the processes on this node
    (:func:`shared_memory_budget`); else, or with False: torch's per-tensor shared memory
    (slower, allocated as batches go). ``batch_size`` (required), ``shuffle``, ``seed`` and
    ``drop_last`` are for HDF5Pairs only: a stream's batch size is its ``StreamConfig``'s, the one
    place it is set. ``kwargs`` go to DataLoader (e.g. ``pin_memory``, ``prefetch_factor``).

    Raises:
        ValueError: ``batch_size`` given with a stream, or missing for HDF5Pairs.
    """
    kwargs.setdefault("persistent_workers", num_workers > 0)  # no fork and warm-up per epoch
    if isinstance(dataset, ShardStream) and batch_size is not None:
        raise ValueError("a ShardStream makes its own batches: set StreamConfig.batch_size, "
                         "not make_loader's batch_size")
    if not isinstance(dataset, ShardStream) and batch_size is None:
        raise ValueError("make_loader of a map-style dataset (HDF5Pairs) needs a batch_size")
    if isinstance(dataset, ShardStream):
        if dataset.config.transforms and not PairRealism.handles(dataset.config.transforms):
            stream = dataset
        else:
            stream = dataset.with_config(image_dtype="uint8")
            if shared_slots and kwargs["persistent_workers"]:  # vipcdata.streaming.transport: why
                arena = transport_arena(stream.config, num_workers, kwargs.get("prefetch_factor") or 2,
                                        allocate=False)
                free = shared_memory_free()
                need, _ = shared_memory_budget(arena.total_bytes)
                if free is not None and need > free:
                    # Writing past a full /dev/shm kills a worker with SIGBUS: fall back before
                    # any worker starts (Docker gives 64 MB by default; --shm-size raises it).
                    ranks = local_processes()
                    whose = f" of the {ranks} processes on this node" if ranks > 1 else ""
                    warn(f"/dev/shm has {free / 2**20:.0f} MB free, the batch slots{whose} need "
                         f"{need / 2**20:.0f} MB: using per-tensor shared memory "
                         "instead (slower; raise /dev/shm, e.g. docker run --shm-size=1g)")
                else:
                    stream.arena = arena.allocate()
                    hold(stream.arena)
        return PairLoader(DataLoader(stream, batch_size=None, num_workers=num_workers,
                                     **kwargs), dataset, device)
    rank, world = dist_info()
    if world > 1:
        sampler = torch.utils.data.DistributedSampler(dataset, world, rank, shuffle=shuffle,
                                                      seed=seed, drop_last=drop_last)
    elif shuffle:
        sampler = torch.utils.data.RandomSampler(dataset,
                                                 generator=torch.Generator().manual_seed(seed))
    else:
        sampler = None
    collate = functools.partial(collate_pairs, cfg=dataset.pairs, image_dtype="uint8")
    return PairLoader(DataLoader(dataset, batch_size=batch_size, sampler=sampler,
                                 num_workers=num_workers, collate_fn=collate,
                                 drop_last=drop_last, **kwargs), dataset, device)
