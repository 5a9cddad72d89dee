"""Batch transport from DataLoader workers through shared memory slots made before the fork.

A DataLoader worker normally sends each tensor of a batch in a new shared memory segment: the
worker creates and faults in fresh pages, hands a file descriptor over a socket, and the
consuming process maps it, reads it once and unmaps it. For the loaders' uint8 transport batches
(~0.2 MB per pair) that costs about as much CPU as making the pair. :class:`SlotArena` replaces
it with a fixed set of slots per worker, allocated once and mapped by every process: a worker
writes a batch into one of its free slots and sends only a :class:`SlotRef` (offsets and shapes,
a few hundred bytes); the consumer converts the batch out of the slot into new tensors (the
contract's float32 images need a new buffer anyway) and frees the slot.

Slot states live in a shared (workers, slots) uint8 array: the worker alone sets a slot busy,
the consumer alone sets it free once it has read it. A worker that finds no free slot, or a
batch larger than a slot, falls back to the usual per-tensor segments, so the arena only
changes the speed. Batches the DataLoader drops unread (an epoch abandoned half way) leave
their slots busy until that worker starts its next pass (:meth:`SlotArena.reset`): by then the
DataLoader has drained every batch of the previous pass, so nobody reads them any more. That
holds for persistent workers, the only ones :func:`vipcdata.loaders.make_loader` gives an arena
(non-persistent ones could outlive their iterator and write into slots a new one uses).

Slots take their pages as workers first write them: a full /dev/shm then kills a worker with
SIGBUS. :func:`shared_memory_budget` counts every arena a process holds, times the processes on
the node, so a loader can compare it with :func:`shared_memory_free` before its workers start.
"""

from __future__ import annotations

import gc
import math
import os
import weakref
from dataclasses import dataclass

import numpy as np
import torch

ALIGN = 64  # bytes: each field starts on a cache line


def _aligned(n: int) -> int:
    return -(-n // ALIGN) * ALIGN


def layout_bytes(fields: dict[str, tuple[tuple, np.dtype]]) -> int:
    """Bytes a slot needs for ``{name: (shape, dtype)}`` (fields aligned to 64 bytes)."""
    return sum(_aligned(math.prod(shape) * np.dtype(dtype).itemsize)
               for shape, dtype in fields.values())


@dataclass(frozen=True)
class SlotRef:
    """Where a worker left a batch: ``fields`` maps names to (byte offset in the slot, shape,
    dtype string)."""

    worker: int
    slot: int
    fields: tuple


class SlotArena:
    """``slots`` shared memory slots of ``slot_bytes`` for each of ``workers`` workers.

    Make it in the consuming process before the DataLoader starts its workers (it pickles to
    spawned workers as shared memory handles).
    """

    def __init__(self, workers: int, slots: int, slot_bytes: int, allocate: bool = True):
        if workers < 1 or slots < 1 or slot_bytes < 1:
            raise ValueError("workers, slots and slot_bytes must be >= 1")
        self.workers, self.slots, self.slot_bytes = workers, slots, _aligned(slot_bytes)
        self._memory = self._busy = None
        if allocate:
            self.allocate()

    @property
    def total_bytes(self) -> int:
        """Shared memory the slots take."""
        return self.workers * self.slots * self.slot_bytes

    def allocate(self) -> "SlotArena":
        """Allocate the shared memory (once; ``allocate=False`` lets a caller check the size first)."""
        if self._memory is None:
            self._memory = torch.empty(self.total_bytes, dtype=torch.uint8).share_memory_()
            self._busy = torch.zeros(self.workers, self.slots, dtype=torch.uint8).share_memory_()
        return self

    def _view(self, worker: int, slot: int) -> np.ndarray:
        start = (worker * self.slots + slot) * self.slot_bytes
        return self._memory.numpy()[start:start + self.slot_bytes]

    @staticmethod
    def _field(memory: np.ndarray, offset: int, shape, dtype: np.dtype) -> np.ndarray:
        n = math.prod(shape) * dtype.itemsize
        return memory[offset:offset + n].view(dtype).reshape(shape)

    def reset(self, worker: int) -> None:
        """Free all of ``worker``'s slots: call when the worker starts a pass (module doc)."""
        if 0 <= worker < self.workers:  # a worker beyond the arena has no slots
            self._busy.numpy()[worker] = 0

    def write(self, worker: int, fields: dict[str, tuple[tuple, np.dtype]]):
        """Reserve a free slot of ``worker`` for ``fields`` ({name: (shape, dtype)}).

        Returns:
            (ref, {name: writable array view into the slot}), or None when no slot is free or
            the fields do not fit (use other transport then).
        """
        if not 0 <= worker < self.workers or layout_bytes(fields) > self.slot_bytes:
            return None
        busy = self._busy.numpy()[worker]
        free = np.flatnonzero(busy == 0)
        if not len(free):
            return None
        slot = int(free[0])
        busy[slot] = 1
        memory, offset, specs, arrays = self._view(worker, slot), 0, [], {}
        for name, (shape, dtype) in fields.items():
            dtype = np.dtype(dtype)
            arrays[name] = self._field(memory, offset, shape, dtype)
            specs.append((name, offset, tuple(shape), dtype.str))
            offset += _aligned(arrays[name].nbytes)
        return SlotRef(worker, slot, tuple(specs)), arrays

    def release(self, ref: SlotRef) -> None:
        """Give a slot back to its worker (consumer side, once its contents are read)."""
        self._busy.numpy()[ref.worker, ref.slot] = 0

    def arrays(self, ref: SlotRef) -> dict[str, np.ndarray]:
        """{name: array view} of a written slot (valid until :meth:`release`)."""
        memory = self._view(ref.worker, ref.slot)
        return {name: self._field(memory, offset, shape, np.dtype(dtype))
                for name, offset, shape, dtype in ref.fields}

    def busy_slots(self, worker: int) -> int:
        """How many of ``worker``'s slots are reserved (for tests and diagnostics)."""
        return int(self._busy.numpy()[worker].sum())


def shared_memory_free(path: str = "/dev/shm") -> int | None:
    """Bytes free in the shared memory filesystem (None where there is none, e.g. not Linux)."""
    try:
        st = os.statvfs(path)
    except (OSError, AttributeError):
        return None
    return st.f_bavail * st.f_frsize


# The slot arenas this process has made and still holds (train and validation loaders alike):
# the shared memory budget counts them all.
_ARENAS: weakref.WeakSet = weakref.WeakSet()


def hold(arena: SlotArena) -> None:
    """Count ``arena`` in this process's shared memory budget (:func:`shared_memory_budget`)
    for as long as it lives."""
    _ARENAS.add(arena)


def local_processes() -> int:
    """Processes of this job on this node (torchrun's LOCAL_WORLD_SIZE; 1 without it)."""
    return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))


def shared_memory_budget(new_bytes: int) -> tuple[int, int]:
    """(bytes this node needs, bytes this process's share of it) once a new arena of
    ``new_bytes`` is added: every arena this process holds plus the new one, times the local
    processes, which all make the same loaders.

    The slots' pages are taken as workers first write them, so each process comparing only its
    own arena with the free space at the same moment passes on every rank, and together they
    overfill /dev/shm later (a worker dies with SIGBUS).
    """
    gc.collect()  # loaders already dropped give their arenas back
    mine = sum(a.total_bytes for a in _ARENAS) + new_bytes
    return mine * local_processes(), mine
