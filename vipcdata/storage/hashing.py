"""sha256 digests: the form a manifest holds them in, and one taken beside a reader.

:class:`BackgroundHash` hashes the bytes a shard reader takes on a thread of its own, so that
verifying a shard costs no second read and, with a core to spare, no wait
(docs/BENCHMARKS.md).
"""

from __future__ import annotations

import hashlib
import queue
import re
import threading

_SHA256 = re.compile(r"[0-9a-f]{64}")


def is_sha256(value) -> bool:
    """Whether ``value`` is a sha256 as manifests hold it: 64 lowercase hex digits."""
    return isinstance(value, str) and _SHA256.fullmatch(value) is not None


class BackgroundHash:
    """sha256 of the blocks given to :meth:`update`, in order, taken on a thread of its own
    (hashlib lets go of the GIL for blocks of 2 KiB or more), so that a reader with a core to
    spare does not wait for the hash. At most ``pending`` blocks wait; a reader that gets
    ahead of the hash then waits for it, so the memory held stays bounded."""

    def __init__(self, pending: int = 8):
        self._sha = hashlib.sha256()
        self._queue = queue.Queue(maxsize=pending)
        self._thread = threading.Thread(target=self._run, name="shard-sha256", daemon=True)
        self._thread.start()
        self._digest = None

    def _run(self) -> None:
        while (block := self._queue.get()) is not None:
            self._sha.update(block)

    def update(self, block) -> None:
        self._queue.put(block)

    def hexdigest(self) -> str:
        """The digest of every block given (waits for the thread, which then ends)."""
        if self._digest is None:
            self._queue.put(None)
            self._thread.join()
            self._digest = self._sha.hexdigest()
        return self._digest

    def close(self) -> None:
        """End the thread without a digest (a read given up)."""
        if self._digest is None and self._thread.is_alive():
            self._queue.put(None)
