"""Shards and manifests read from any URL, verified as they stream, with retries and a cache.

Where: a local path or ``file://``; ``http(s)://`` (the standard library: ranged GETs, so a read
that loses its connection resumes at the byte it reached); any other ``scheme://`` through
fsspec (``s3://``, ``gs://``, ``az://``, ``memory://``: the user's backend, the ``s3``, ``gcs``,
``azure`` extras). Shard names in a manifest resolve relative to it (:func:`join_url`).

Trust (docs/CLUSTER.md, "Shards from someone else"): a manifest is data its publisher wrote, so
:func:`shard_location` is the one place its shard names become locations. A name must be
relative to the manifest and stay inside its folder (so on the same scheme and host); ``pipe:``
commands, absolute paths, other schemes or hosts and ``..`` that climbs out are refused in one
line naming the entry, unless ``ReadConfig.allow_foreign_shards``. ``pipe:`` stays available
for what the user names (``--shards``, a ``shard_url`` template).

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

Transient failures (connection reset or closed early, timeouts, HTTP 5xx/408/429) are retried
``ReadConfig.retries`` times with doubling waits; the read goes on at the same byte (``Range``),
or, where a server ignores ranges, the shard is fetched again and the bytes already taken are
passed over, so the reader sees each byte exactly once.

Cache (``ReadConfig.cache_dir``): a remote shard read to its end and verified is kept as
``<cache_dir>/<sha256>.tar`` (written under a temporary name, renamed when verified); later reads
of it are local. Least recently used shards are removed past ``cache_bytes``.
"""

from __future__ import annotations

import hashlib
import http.client
import os
import re
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from . import verified
from .errors import ShardError, shown


@dataclass(frozen=True)
class ReadConfig:
    """How shards are read.

    Attributes:
        verify: check every shard's size and sha256 against the manifest as it streams.
        retries: further attempts after a transient failure, each without progress in between
            (a read that moves on starts counting again).
        backoff: seconds before the first retry, doubled for each one after it ...
        max_backoff: ... up to this.
        timeout: seconds a connection or a read may wait for the server.
        cache_dir: keep verified remote shards here (None: no cache).
        cache_bytes: the most the cache holds; least recently used shards go first.
        allow_foreign_shards: let a manifest name shards outside its own folder (other hosts
            and schemes, absolute paths, ``pipe:`` commands); never the default (module
            docstring).
    """

    verify: bool = True
    retries: int = 5
    backoff: float = 0.5
    max_backoff: float = 8.0
    timeout: float = 60.0
    cache_dir: str | None = None
    cache_bytes: int = 50 * 10 ** 9
    allow_foreign_shards: bool = False

    def __post_init__(self):
        if self.retries < 0 or self.backoff < 0 or self.max_backoff < 0 or self.timeout <= 0:
            raise ValueError("retries, backoff and max_backoff must be >= 0, timeout > 0")
        if self.cache_bytes < 0:
            raise ValueError("cache_bytes must be >= 0")


def local_path(url) -> str | None:
    """The local path ``url`` names (a plain path or ``file://``), else None."""
    s = str(url)
    if s.startswith("file://"):
        return urllib.parse.unquote(urllib.parse.urlparse(s).path)
    if "://" in s or s.startswith("pipe:"):
        return None
    return s


def is_http(url: str) -> bool:
    return url.startswith(("http://", "https://"))


def join_url(base: str, name: str) -> str:
    """``name`` (a manifest's shard entry) relative to the manifest at ``base``: a sibling of
    it, unless ``name`` is itself absolute (a URL or an absolute path)."""
    if "://" in name or name.startswith(("/", "pipe:")):
        return name
    if "://" not in base:
        return str(Path(base).parent / name)
    return base.rsplit("/", 1)[0] + "/" + name


_SHA256 = re.compile(r"[0-9a-f]{64}")


def is_sha256(value) -> bool:
    """Whether ``value`` is a sha256 as manifests hold it: 64 lowercase hex digits."""
    return isinstance(value, str) and _SHA256.fullmatch(value) is not None


_SCHEME = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*:")  # pipe:, file:, http:, s3:, c: ...
FOREIGN_HINT = "--allow-foreign-shards if you trust its publisher"
FOREIGN_HELP = ("Let a manifest name shards outside its own folder: pipe: commands, absolute "
                "paths, file://, other schemes or hosts, '..' above it. Refused by default; "
                "only for a publisher you trust (docs/CLUSTER.md, \"Shards from someone "
                "else\").")  # the --allow-foreign-shards help of `vipc` and `xmfnet`


def shard_location(manifest: str, name, allow_foreign: bool,
                   template: str | None = None) -> str:
    """Where the manifest at ``manifest`` says shard ``name`` is: :func:`join_url`, or
    ``template.format(name=...)`` (the name shell-quoted in a ``pipe:`` template).

    Unless ``allow_foreign``, ``name`` must be a relative path that stays inside the manifest's
    folder (for a local manifest also once symlinks are followed): no scheme (``pipe:``,
    ``file:``, ``http:``, ...), no leading ``/``, no ``..`` that climbs out (also when
    percent-encoded), no backslash or control character.

    Raises:
        ShardError: one line naming the manifest and the entry.
    """
    where = f"{local_path(manifest) or manifest}: shard entry {shown(name)}"
    if not isinstance(name, str) or not name:
        raise ShardError(f"{where}: not a shard name")
    if not allow_foreign:
        why = foreign_reason(name)
        if why is None and local_path(manifest) is not None and template is None:
            folder = os.path.realpath(Path(local_path(manifest)).parent)
            real = os.path.realpath(Path(folder) / name)
            if os.path.commonpath([folder, real]) != folder:
                why = "a symlink that leads outside the manifest's folder"
        if why is not None:
            raise ShardError(f"{where}: refused, {why} ({FOREIGN_HINT})")
    if template is None:
        return join_url(manifest, name)
    if template.startswith("pipe:"):
        import shlex

        return template.format(name=shlex.quote(name))
    return template.format(name=name)


def foreign_reason(name: str) -> str | None:
    """Why a manifest's shard name leaves the manifest's folder, or None when it does not."""
    if name.startswith("pipe:"):
        return "a command (pipe:)"
    if _SCHEME.match(name) or "://" in name:
        return "a URL of its own (another scheme or host)"
    if name.startswith("/"):
        return "an absolute path"
    if "\\" in name or any(ord(c) < 32 or ord(c) == 127 for c in name):
        return "a backslash or control character in the name"
    for form in (name, urllib.parse.unquote(name)):
        parts = []
        for part in form.split("/"):
            if part == "..":
                if not parts:
                    return "a path that climbs above the manifest's folder"
                parts.pop()
            elif part not in ("", "."):
                parts.append(part)
    return None


def resolve_source(spec: str, split: str):
    """What ``xmfnet --shards SPEC`` names: a manifest URL (str) or a list of shard URLs.

    * a local folder: its ``<split>.json``; a local ``*.json``: that manifest;
    * a URL ending in ``.json``: that manifest; another URL without a brace pattern or ``.tar``:
      a folder, its ``<split>.json`` (what ``vipc shard --out URL`` writes);
    * a brace pattern or ``.tar`` names (local or URL, ``pipe:``): those shards.

    Raises:
        ValueError: one line naming the local path that does not exist, or a pattern that
            expands to nothing.
    """
    spec = str(spec)
    pattern = "{" in spec or spec.endswith(".tar") or spec.startswith("pipe:")
    path = local_path(spec)
    if path is not None and not pattern:
        p = Path(path)
        if p.is_dir():
            p = p / f"{split}.json"
        if not p.is_file():
            raise ValueError(f"{p} does not exist")
        return str(p)
    if path is None and not pattern:
        return spec if spec.endswith(".json") else f"{spec.rstrip('/')}/{split}.json"
    import webdataset as wds

    urls = list(wds.shardlists.expand_urls(spec))
    if not urls:
        raise ValueError(f"no shards in {spec!r}")
    for url in urls:
        p = local_path(url)
        if p is not None and not os.path.isfile(p):
            raise ValueError(f"{p} does not exist")
    return urls


# -- reading -------------------------------------------------------------------------------------


def _transient(e: BaseException) -> bool:
    """A failure worth retrying: the network or the server, not the request."""
    if isinstance(e, urllib.error.HTTPError):
        return e.code >= 500 or e.code in (408, 429)
    if isinstance(e, urllib.error.URLError):
        return not isinstance(e.reason, (FileNotFoundError, PermissionError))
    if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    return isinstance(e, (OSError, http.client.HTTPException, socket.timeout))


def _describe(e: BaseException) -> str:
    if isinstance(e, urllib.error.HTTPError):
        return f"HTTP {e.code} {e.reason}"
    if isinstance(e, urllib.error.URLError):
        return f"{type(e.reason).__name__}: {e.reason}"
    return f"{type(e).__name__}: {e}"


def _missing(e: BaseException) -> bool:
    return isinstance(e, FileNotFoundError) or (
        isinstance(e, urllib.error.HTTPError) and e.code in (404, 410))


class MappedTar:
    """A read-only stream over a memory-mapped local shard:
    :func:`vipcdata.storage.tar_reader.iter_tar` gets payloads of ``zero_copy`` bytes or more
    as memoryviews into the page cache (no copy, no fresh memory to fault in; pages a loader
    never touches, e.g. unused raw views, are never read), smaller reads as bytes. Views keep
    the mapping alive after :meth:`close`."""

    def __init__(self, path, zero_copy: int = 1 << 16):
        import mmap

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


class RemoteReader:
    """``read(n)`` over one remote object (HTTP or fsspec) that survives dropped connections:
    after a transient failure it waits (``ReadConfig`` backoff) and reopens at the byte it
    reached. ``size`` is the object's length as the first response gave it (None if unknown);
    ``requests`` counts the connections opened."""

    def __init__(self, url: str, cfg: ReadConfig):
        self.url, self.cfg = url, cfg
        self.pos, self.size, self.requests = 0, None, 0
        self._f = None
        self._retrying(lambda: None)  # the first connection: the size is known from here

    def _open(self) -> None:
        self.requests += 1
        if is_http(self.url):
            headers = {"Range": f"bytes={self.pos}-"} if self.pos else {}
            resp = urllib.request.urlopen(urllib.request.Request(self.url, headers=headers),
                                          timeout=self.cfg.timeout)
            if resp.status == 206:  # "bytes START-END/TOTAL"
                m = re.fullmatch(r"bytes (\d+)-\d+/(\d+|\*)",
                                 resp.headers.get("Content-Range", "").strip())
                if not m or int(m.group(1)) != self.pos:
                    resp.close()
                    raise ConnectionResetError(f"range reply {m and m.group(0)!r} does not "
                                               f"start at byte {self.pos}")
                size = None if m.group(2) == "*" else int(m.group(2))
            else:
                length = resp.headers.get("Content-Length")
                size = int(length) if length and length.isdigit() else None
                skip = self.pos  # no ranges: fetched again, what was read is passed over
                while skip:
                    got = resp.read(min(skip, 1 << 20))
                    if not got:
                        resp.close()
                        raise ConnectionResetError("connection closed while refetching")
                    skip -= len(got)
            if self.size is None:
                self.size = size
            elif size is not None and size != self.size:
                resp.close()
                raise ShardError(f"{self.url}: changed while being read ({self.size} bytes, "
                                 f"then {size})")
            self._f = resp
        else:
            import fsspec

            f = fsspec.open(self.url, "rb").open()
            if self.pos:
                f.seek(self.pos)
            if self.size is None:
                self.size = getattr(f, "size", None)
            self._f = f

    def _retrying(self, action):
        attempt = 0
        while True:
            start = self.pos
            try:
                if self._f is None and not self._at_end():
                    self._open()
                return action()
            except ShardError:
                raise
            except ImportError as e:
                raise ShardError(f"{self.url}: cannot open this location ({e})") from None
            except Exception as e:
                self._drop()
                if _missing(e):
                    raise ShardError(f"{self.url}: missing ({_describe(e)})") from None
                if self.pos > start:  # it moved on before failing: a fresh count
                    attempt = 0
                if not _transient(e) or attempt >= self.cfg.retries:
                    tries = f" after {attempt + 1} attempts" if _transient(e) else ""
                    raise ShardError(f"{self.url}: read failed{tries} at byte {self.pos} "
                                     f"({_describe(e)})") from None
                time.sleep(min(self.cfg.max_backoff, self.cfg.backoff * 2 ** attempt))
                attempt += 1

    def read(self, n: int = -1) -> bytes:
        """``n`` bytes (fewer at the end). What arrives before a failure is kept: the retry
        asks for the rest only."""
        if n is None or n < 0:
            parts = []
            while chunk := self.read(1 << 22):
                parts.append(chunk)
            return b"".join(parts)
        parts, want = [], n

        def more():
            nonlocal want
            while want and not self._at_end():
                f = self._f
                data = f.read1(want) if hasattr(f, "read1") else f.read(want)
                if not data:
                    if self.size is not None and self.pos < self.size:
                        # http.client reports a connection closed early as the body's end
                        raise ConnectionResetError(f"connection closed at byte {self.pos} "
                                                   f"of {self.size}")
                    return
                parts.append(data)
                self.pos += len(data)
                want -= len(data)

        self._retrying(more)
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def _at_end(self) -> bool:
        """Every byte of a known size read (a connection lost after the last one is not
        reopened: a range past the end would be refused)."""
        return self.size is not None and self.pos >= self.size

    def _drop(self) -> None:
        if self._f is not None:
            try:
                self._f.close()
            except Exception:
                pass
        self._f = None

    def close(self) -> None:
        self._drop()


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


_BLOCK = 1 << 20  # bytes hashed (and fetched, for streams) at a time


class BackgroundHash:
    """sha256 of the blocks given to :meth:`update`, in order, taken on a thread of its own
    (hashlib lets go of the GIL for blocks of 2 KiB or more), so that a reader with a core to
    spare does not wait for the hash. At most ``pending`` blocks wait; a reader that gets
    ahead of the hash then waits for it, so the memory held stays bounded."""

    def __init__(self, pending: int = 8):
        import queue
        import threading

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
