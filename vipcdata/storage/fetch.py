"""Shards and manifests read from any URL, verified as they stream, with retries and a cache.

This module puts the reading rooms together: where a name points (:mod:`.locations`, with the
trust rule for a manifest's shard names), how to read (:mod:`.read_config`), remote bytes with
retries (:mod:`.remote_reader`), local files memory-mapped (:mod:`.mapped_tar`), the digest
taken beside the reader (:mod:`.hashing`) and verified remote shards kept (:mod:`.cache`).

Integrity: :func:`open_shard` hashes the bytes as the reader takes them (sha256 of what passes
through, no second read, on a thread beside the reader: :class:`BackgroundHash`) and compares
size and digest with the manifest's when the shard ends (:meth:`ShardReader.finish`); a size
that differs from the manifest's is refused before any sample is read. Remote bytes are
verified on every read (each fetch may differ); a local file (a path, ``file://``, a cached
shard) once per machine and file version (:mod:`vipcdata.storage.verified`): it is hashed again
when its size, modification or change time, device or inode differ from those of the verified
read, so a file rewritten in place is checked again, while later epochs, other workers and
ranks of the node and later runs over unchanged files do not pay the hash. ``vipc shard``
records the shards it wrote from the digest it took as it wrote them. Every failure is a
:class:`vipcdata.storage.errors.ShardError` whose one-line message names the shard and what
differs.
"""

from __future__ import annotations

import os

from . import verified
from .cache import ShardCache
from .errors import ShardError
from .hashing import BackgroundHash, is_sha256
from .locations import (FOREIGN_HELP, FOREIGN_HINT, foreign_reason, is_http, join_url, local_path,
                        resolve_source, shard_location)
from .mapped_tar import MappedTar
from .read_config import ReadConfig
from .remote_reader import RemoteReader

# The reading API's public path, as docs and users import it (``vipcdata.storage.fetch.X``);
# each name's one home is the module it comes from.
__all__ = ["FOREIGN_HELP", "FOREIGN_HINT", "BackgroundHash", "MappedTar", "ReadConfig",
           "RemoteReader", "ShardCache", "ShardReader", "foreign_reason", "is_http", "is_sha256",
           "join_url", "local_path", "open_shard", "read_bytes", "resolve_source",
           "shard_location"]

_BLOCK = 1 << 20  # bytes hashed (and fetched, for streams) at a time


def read_bytes(url: str, cfg: ReadConfig = ReadConfig(), limit: int | None = None) -> bytes:
    """The whole object at ``url`` (a manifest), local or remote, with retries.

    Raises:
        ShardError: unreadable, or more than ``limit`` bytes (None: any size), refused before
            more than ``limit + 1`` bytes are held.
    """
    path = local_path(url)
    try:
        if path is not None:
            with open(path, "rb") as f:
                data = f.read(-1 if limit is None else limit + 1)
        else:
            reader = RemoteReader(url, cfg)
            try:
                data = reader.read(-1 if limit is None else limit + 1)
            finally:
                reader.close()
    except OSError as e:
        raise ShardError(f"{path or url}: cannot read ({type(e).__name__}: {e})") from None
    if limit is not None and len(data) > limit:
        raise ShardError(f"{path or url}: more than {limit} bytes")
    return data


class ShardReader:
    """The bytes of one shard as :func:`vipcdata.storage.tar_reader.iter_tar` reads them, hashed
    on the way (``sha256``/``size`` None: not checked). ``finish()`` reads what is left, checks
    size and digest, and keeps a shard being cached; ``close()`` gives everything back.

    The tar reader asks for a 512-byte header, a payload and its padding per member: rather than
    hash (and fetch) each, a memory-mapped file is hashed in 1 MiB blocks behind the read
    position, and a stream is fetched in 1 MiB blocks, each hashed and cached once, that the
    small reads are served from.

    Raises (from ``read``/``finish``):
        ShardError: a failed read (after retries), or bytes that differ from the manifest's.
    """

    def __init__(self, raw, url: str, size: int | None, sha256: str | None,
                 cache: "ShardCache | None" = None, version: tuple | None = None):
        self.raw, self.url, self.size, self.sha256 = raw, url, size, sha256
        self.version = version  # a local file's: remembered once verified
        self._hash = BackgroundHash() if sha256 else None
        self.read_bytes = 0
        self.cache = cache
        self._tee = cache.begin(sha256) if cache is not None else None
        self.finished = False
        self._mapped = isinstance(raw, MappedTar)
        self._hashed = 0  # mapped: bytes hashed so far
        self._buf, self._off = b"", 0  # streams: the current block and the position in it

    @property
    def verifies(self) -> bool:
        return self._hash is not None or self.size is not None

    @property
    def hashes(self) -> bool:
        """Whether this read takes the sha256 (False: unchecked, or this file version was
        verified before)."""
        return self._hash is not None

    @property
    def caching(self) -> bool:
        return self._tee is not None

    def _took(self, data) -> None:
        if self._hash is not None:
            self._hash.update(data)
        if self._tee is not None:
            self._tee.write(data)
        self.read_bytes += len(data)

    def read(self, n: int = -1):
        if self._mapped:
            data = self.raw.read(n)
            pos = self.raw.tell()
            if self._hash is not None and pos - self._hashed >= _BLOCK:
                self._hash.update(self.raw.view[self._hashed:pos])
                self._hashed = pos
            self.read_bytes = pos
            return data
        if n is None or n < 0:
            parts = []
            while chunk := self.read(_BLOCK):
                parts.append(chunk)
            return b"".join(parts)
        if self._off == len(self._buf) and n >= _BLOCK:  # a large payload: straight through
            data = self.raw.read(n)
            self._took(data)
            return data
        out = []
        while n:
            if self._off == len(self._buf):
                self._buf, self._off = self.raw.read(_BLOCK), 0
                if not self._buf:
                    break
                self._took(self._buf)
            take = min(n, len(self._buf) - self._off)
            out.append(self._buf[self._off:self._off + take])
            self._off += take
            n -= take
        return out[0] if len(out) == 1 else b"".join(out)

    def finish(self) -> None:
        if self._mapped:
            end = len(self.raw.view)
            if self._hash is not None:
                self._hash.update(self.raw.view[self._hashed:end])
            self._hashed = self.read_bytes = end
        else:
            self._buf, self._off = b"", 0  # what is left of the block was hashed already
            while self.read(_BLOCK):
                pass
        if self.size is not None and self.read_bytes != self.size:
            raise ShardError(f"{self.url}: {'truncated' if self.read_bytes < self.size else 'changed'}"
                             f" ({self.read_bytes} bytes, the manifest says {self.size})")
        if self._hash is not None and self._hash.hexdigest() != self.sha256:
            raise ShardError(f"{self.url}: corrupt (sha256 {self._hash.hexdigest()[:16]}... "
                             f"differs from the manifest's {self.sha256[:16]}...; size "
                             f"{self.read_bytes} bytes as listed)")
        self.finished = True
        if self.version is not None and self._hash is not None:
            verified.remember(self.version)
        if self._tee is not None:
            self.cache.commit(self._tee, self.sha256)
            self._tee = None

    def close(self) -> None:
        if self._hash is not None:
            self._hash.close()
        if self._tee is not None:
            self.cache.abort(self._tee)
            self._tee = None
        try:
            self.raw.close()
        except Exception:  # a pipe closed early reports a broken pipe; nothing was lost
            pass


def _size_check(url: str, actual: int | None, size: int | None) -> None:
    if size is not None and actual is not None and actual != size:
        what = "truncated" if actual < size else "changed"
        raise ShardError(f"{url}: {what} ({actual} bytes, the manifest says {size})")


def open_shard(url: str, size: int | None = None, sha256: str | None = None,
               cfg: ReadConfig = ReadConfig()) -> ShardReader:
    """A :class:`ShardReader` over the shard at ``url``: local files memory-mapped
    (:class:`MappedTar`), ``http(s)``/fsspec URLs through
    :class:`RemoteReader` (or the cache), ``pipe:`` and the rest through WebDataset's
    ``gopen``. ``size``/``sha256``: the manifest's, checked unless ``cfg.verify`` is off.

    Raises:
        ShardError: missing, unreadable, or its size is not the manifest's.
    """
    if not cfg.verify:
        size = sha256 = None
    path = local_path(url)
    cache = ShardCache(cfg.cache_dir, cfg.cache_bytes) if cfg.cache_dir and sha256 and \
        path is None and not url.startswith("pipe:") else None
    if cache is not None:
        hit = cache.lookup(sha256, size)
        if hit is not None:
            path, cache = hit, None
    version = None
    try:
        if path is not None:
            if not os.path.isfile(path):
                raise ShardError(f"{url}: " + ("not a regular file" if os.path.exists(path)
                                              else "missing (no such file)"))
            actual = os.path.getsize(path)
            _size_check(url, actual, size)
            if sha256:
                version = verified.version(path, sha256)
                if verified.known(version):  # this very file verified before: not hashed again
                    sha256, version = None, None
            raw = MappedTar(path) if actual else open(path, "rb")
        elif is_http(url) or "://" in url:
            raw = RemoteReader(url, cfg)
            try:
                _size_check(url, raw.size, size)
            except ShardError:
                raw.close()
                raise
        else:
            from webdataset.gopen import gopen

            raw = gopen(url, "rb")
    except ShardError:
        raise
    except Exception as e:
        raise ShardError(f"{url}: cannot open ({type(e).__name__}: {e})") from None
    return ShardReader(raw, url, size, sha256, cache, version)
