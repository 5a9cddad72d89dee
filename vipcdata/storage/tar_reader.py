"""Reading tar shards: samples (``{field: bytes, "__key__": key}``) grouped by key, as streaming
and `vipc inspect` take them.

A small reader of its own (ustar, pax and GNU long names; every header checksummed) instead of
Python's tarfile, whose per-member cost is a sizeable share of a training pair's
(docs/BENCHMARKS.md); the stream it reads is any object with ``read(n)``, e.g. those
:func:`vipcdata.storage.fetch.open_shard` returns.
"""

from __future__ import annotations

import re
import tarfile

from .errors import ShardError, shown

BLOCK = tarfile.BLOCKSIZE
_ZERO_BLOCK = bytes(BLOCK)
# A shard may come from anyone: members are refused rather than passed over when they are not
# what `vipc shard` writes (links, devices, names that climb out, repeats), and no header can
# make the reader hold more than MAX_SAMPLE_BYTES for one sample (far above a legitimate one:
# 24 raw views of 224 px are 4.8 MB, of 1024 px 0.1 GB) or a name record of MAX_NAME_BYTES.
MAX_SAMPLE_BYTES = 1 << 30
MAX_NAME_BYTES = 1 << 16
_KINDS = {b"1": "a hard link", b"2": "a symbolic link", b"K": "a link", b"3": "a device",
          b"4": "a device", b"6": "a FIFO"}
_FILES = (b"0", b"\0", b"7")  # regular files (7: contiguous)
_RECORDS = (b"x", b"L", b"g")  # pax and GNU long-name records, global pax headers: no member
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


def _read_exact(stream, n: int) -> bytes:
    data = stream.read(n)
    while len(data) < n:  # raw streams may return short reads
        more = stream.read(n - len(data))
        if not more:
            break
        data += more
    return data


def _tar_number(field: bytes) -> int:
    if field[:1] and field[0] & 0x80:  # base-256 (GNU) for sizes >= 8 GiB
        return int.from_bytes(field[1:], "big")
    return int(field.rstrip(b"\0 ").strip() or b"0", 8)


def _header_ok(header: bytes) -> bool:
    stored = _tar_number(header[148:156])
    return stored == sum(header) - sum(header[148:156]) + 8 * 32


def _pax_path(payload: bytes) -> str | None:
    for rec in payload.decode("utf-8", "replace").splitlines():
        _, _, kv = rec.partition(" ")
        if kv.startswith("path="):
            return kv[5:]
    return None


def _refused(url: str, key: str, name: str, at: int, why: str) -> ShardError:
    return ShardError(f"{url}: sample {shown(key)}: member {shown(name)} (at byte {at}) "
                      f"refused: {why}")


def _header_name(header: bytes) -> str:
    name = header[:100].rstrip(b"\0").decode("utf-8", "replace")
    if header[257:262] == b"ustar" and header[345:500].strip(b"\0"):
        name = header[345:500].rstrip(b"\0").decode("utf-8", "replace") + "/" + name
    return name


def iter_tar(stream, url: str):
    """Samples ({field: bytes, "__key__": key}) of a tar stream, grouped by key (module
    docstring). Member ``<dir>/<stem>.<suffix>`` has key ``<dir>/<stem>`` and field
    ``<suffix>`` (WebDataset's rule: the first dot). Folders and names without a dot are
    passed over.

    Raises:
        ShardError: the tar is truncated or a header is corrupt (names ``url``); a member is
            a link, a device, a FIFO or of another unknown type, has an absolute or ``..``
            name, repeats a member of its sample or a key seen before, or would make its
            sample hold more than ``MAX_SAMPLE_BYTES`` (names ``url``, the sample and the
            member), checked before its payload is read.
    """
    current: dict = {}
    held = 0  # payload bytes in ``current``
    seen: set = set()  # keys of the samples yielded
    long_name = None
    offset = 0
    while True:
        header = _read_exact(stream, BLOCK)
        if len(header) < BLOCK:
            raise ShardError(f"{url}: truncated shard (ends at byte {offset + len(header)} "
                             f"without an end-of-archive block)")
        if header == _ZERO_BLOCK:
            break
        try:
            ok = _header_ok(header)
            size = _tar_number(header[124:136])
        except ValueError:
            ok = False
        if not ok:
            raise ShardError(f"{url}: corrupt shard (bad tar header at byte {offset})")
        kind, at = header[156:157], offset
        member = kind not in _RECORDS
        if not member and size > MAX_NAME_BYTES:
            raise ShardError(f"{url}: header record at byte {at} claims {size} bytes (more "
                             f"than {MAX_NAME_BYTES})")
        if member:
            name = long_name if long_name is not None else _header_name(header)
            long_name = None
            prefix, _, base = name.rpartition("/")
            stem, dot, suffix = base.partition(".")
            key = f"{prefix}/{stem}" if prefix else stem
            if kind not in _FILES and kind != b"5":
                raise _refused(url, key, name, at, _KINDS.get(kind, f"member type {kind!r}"))
            if name[:1] == "/" or ".." in name.split("/"):
                raise _refused(url, key, name, at, "an absolute or '..' name")
            if _CONTROL.search(name):
                raise _refused(url, key, name, at, "a control character in its name")
            if size > MAX_SAMPLE_BYTES:
                raise _refused(url, key, name, at, f"{size} bytes, more than a sample may "
                                                   f"hold ({MAX_SAMPLE_BYTES})")
            member = kind in _FILES and bool(dot)
        if member:
            if current and current["__key__"] != key:
                seen.add(current["__key__"])
                yield current
                current, held = {}, 0
            if key in seen:
                raise _refused(url, key, name, at, "a duplicate key (its sample appeared "
                                                   "before)")
            if suffix in current:
                raise _refused(url, key, name, at, "a duplicate member")
            if held + size > MAX_SAMPLE_BYTES:
                raise _refused(url, key, name, at, f"{size} bytes would make its sample more "
                                                   f"than {MAX_SAMPLE_BYTES} bytes")
        payload = _read_exact(stream, size)
        pad = _read_exact(stream, -size % BLOCK)
        if len(payload) < size or len(pad) < -size % BLOCK:
            raise ShardError(f"{url}: truncated shard (member at byte {at} cut short)")
        offset += BLOCK + size + len(pad)
        if kind == b"x":
            long_name = _pax_path(payload)
        elif kind == b"L":
            long_name = payload.rstrip(b"\0").decode("utf-8", "replace")
        elif member:
            current["__key__"] = key
            current[suffix] = payload
            held += size
    if current:
        yield current
