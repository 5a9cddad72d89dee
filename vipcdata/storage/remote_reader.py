"""``read(n)`` over a remote object (``http(s)://`` or any fsspec URL) that survives failures.

``http(s)`` goes through the standard library with ranged GETs, so a read that loses its
connection resumes at the byte it reached; other schemes through fsspec, which seeks. Transient
failures (connection reset or closed early, timeouts, HTTP 5xx/408/429) are retried
``ReadConfig.retries`` times with doubling waits; the read goes on at the same byte
(``Range``), or, where a server ignores ranges, the object is fetched again and the bytes
already taken are passed over, so the reader sees each byte exactly once. Every failure that
is not retried is a :class:`vipcdata.storage.errors.ShardError` naming the URL.
"""

from __future__ import annotations

import http.client
import re
import socket
import time
import urllib.error
import urllib.request

from .errors import ShardError
from .locations import is_http
from .read_config import ReadConfig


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
