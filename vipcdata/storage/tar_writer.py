"""Writing tar shards: one ``.tar`` built under a temporary name with deterministic headers
(mtime 0, owner 0, mode 0644, no user or group names), so the same samples give the same bytes,
and the sizes a shard will have, so a writer can close it before it passes a limit.
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from pathlib import Path

BLOCK = tarfile.BLOCKSIZE


def member_size(payload_len: int) -> int:
    """Bytes a member takes in a ustar/pax tar: header + payload padded to 512."""
    return BLOCK + -(-payload_len // BLOCK) * BLOCK


def sample_tar_size(key: str, fields) -> int:
    """Bytes a sample adds to a tar (names over 100 characters: a pax header, counted as three
    more blocks, an upper bound)."""
    total = 0
    for name, data in fields:
        member = f"{key}.{name}"
        total += member_size(len(data)) + (0 if len(member) <= 100 else 3 * BLOCK)
    return total


def closed_size(size: int) -> int:
    """Size of a tar once closed: two zero blocks, padded to a whole record."""
    return -(-(size + 2 * BLOCK) // tarfile.RECORDSIZE) * tarfile.RECORDSIZE


class _HashingFile:
    """Write-through file wrapper that hashes and counts what is written."""

    def __init__(self, f):
        self._f, self.sha = f, hashlib.sha256()
        self.size = 0

    def write(self, data):
        self.sha.update(data)
        self.size += len(data)
        return self._f.write(data)

    def tell(self):
        return self.size


class TarShard:
    """One tar shard being written to ``.<name>.tmp`` (deterministic headers)."""

    def __init__(self, path: Path):
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp")
        self._file = open(self.tmp, "wb")
        self._hash = _HashingFile(self._file)
        self._tar = tarfile.open(fileobj=self._hash, mode="w", format=tarfile.PAX_FORMAT)
        self.samples = self.pairs = 0
        self.categories: dict[str, list[int]] = {}

    def add(self, key: str, fields, synset: str, pairs: int) -> None:
        """Append one sample: ``fields`` [(suffix, payload bytes)] become members
        ``<key>.<suffix>``, in order; ``synset`` and ``pairs`` count into the manifest record."""
        for name, data in fields:
            info = tarfile.TarInfo(f"{key}.{name}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            self._tar.addfile(info, io.BytesIO(data))
        self.samples += 1
        self.pairs += pairs
        counts = self.categories.setdefault(synset, [0, 0])
        counts[0] += 1
        counts[1] += pairs

    @property
    def size(self) -> int:
        return self._hash.size

    def close(self) -> dict:
        """Finish, rename into place, return the manifest record."""
        self._tar.close()
        self._file.close()
        os.replace(self.tmp, self.path)
        return {"url": self.path.name, "nsamples": self.samples, "pairs": self.pairs,
                "bytes": self._hash.size, "sha256": self._hash.sha.hexdigest(),
                "categories": {k: self.categories[k] for k in sorted(self.categories)}}

    def abort(self) -> None:
        self._tar.close()
        self._file.close()
        self.tmp.unlink(missing_ok=True)
