"""A local shard memory-mapped, read as a stream whose large payloads are views, not copies."""

from __future__ import annotations

import mmap


class MappedTar:
    """A read-only stream over a memory-mapped local shard:
    :func:`vipcdata.storage.tar_reader.iter_tar` gets payloads of ``zero_copy`` bytes or more
    as memoryviews into the page cache (no copy, no fresh memory to fault in; pages a loader
    never touches, e.g. unused raw views, are never read), smaller reads as bytes. Views keep
    the mapping alive after :meth:`close`."""

    def __init__(self, path, zero_copy: int = 1 << 16):
        with open(path, "rb") as f:
            self._view = memoryview(mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ))
        self._pos, self.zero_copy = 0, zero_copy

    def read(self, n: int = -1):
        start = self._pos
        end = len(self._view) if n < 0 else min(start + n, len(self._view))
        self._pos = end
        chunk = self._view[start:end]
        return chunk if end - start >= self.zero_copy else chunk.tobytes()

    def tell(self) -> int:
        return self._pos

    @property
    def view(self) -> memoryview:
        """The whole mapped file."""
        return self._view

    def close(self) -> None:
        self._view = memoryview(b"")
