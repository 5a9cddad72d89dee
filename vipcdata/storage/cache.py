"""The local cache of verified remote shards (``ReadConfig.cache_dir``).

A remote shard read to its end and verified is kept as ``<cache_dir>/<sha256>.tar`` (written
under a temporary name, renamed when verified); later reads of it are local. Least recently
used shards are removed past ``ReadConfig.cache_bytes``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from .errors import ShardError, shown
from .hashing import is_sha256


class ShardCache:
    """Verified shards under ``root`` named by their sha256; at most ``max_bytes`` in all
    (least recently used, by modification time, which a hit renews, removed first). Safe for
    several processes: files appear by rename, a file removed while another process reads it
    stays readable to that process."""

    def __init__(self, root, max_bytes: int):
        self.root, self.max_bytes = Path(root), int(max_bytes)

    def path(self, sha256: str) -> Path:
        """``root/<sha256>.tar``; a digest that is not 64 hex digits names no file (it could
        climb out of ``root``)."""
        if not is_sha256(sha256):
            raise ShardError(f"cache {self.root}: {shown(sha256)} is not a sha256 (64 hex "
                             f"digits)")
        return self.root / f"{sha256}.tar"

    def lookup(self, sha256: str, size: int | None) -> str | None:
        p = self.path(sha256)
        try:
            if size is not None and p.stat().st_size != size:
                return None
            os.utime(p)  # recently used
        except OSError:
            return None
        return str(p)

    def begin(self, sha256: str):
        self.path(sha256)  # the digest checked before it names a file
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{sha256}.{os.getpid()}.{time.monotonic_ns()}.tmp"
        return open(tmp, "wb")

    def abort(self, tee) -> None:
        tee.close()
        Path(tee.name).unlink(missing_ok=True)

    def commit(self, tee, sha256: str) -> None:
        tee.close()
        size = Path(tee.name).stat().st_size
        if size > self.max_bytes:
            Path(tee.name).unlink(missing_ok=True)
            return
        os.replace(tee.name, self.path(sha256))
        self.evict(keep=self.path(sha256))

    def evict(self, keep: Path | None = None) -> None:
        entries = []
        for p in self.root.glob("*.tar"):
            try:
                st = p.stat()
            except OSError:
                continue
            entries.append((st.st_mtime, st.st_size, p))
        total = sum(e[1] for e in entries)
        for _, size, p in sorted(entries, key=lambda e: e[0]):
            if total <= self.max_bytes:
                break
            if p == keep:
                continue
            p.unlink(missing_ok=True)
            total -= size
