"""Reading tar shards: samples (``{field: bytes, "__key__": key}``) grouped by key, as streaming
and `vipc inspect` take them.

A small reader of its own (ustar, pax and GNU long names; every header checksummed) instead of
Python's tarfile, whose per-member cost is a sizeable share of a training pair's
(docs/BENCHMARKS.md); the stream it reads is any object with ``read(n)``, e.g. those
:func:`vipcdata.storage.fetch.open_shard` returns.
"""

from __future__ import annotations

import tarfile

from .errors import ShardError

BLOCK = tarfile.BLOCKSIZE
_ZERO_BLOCK = bytes(BLOCK)
# A shard may come from anyone: members are refused rather than passed over when they are not
# what `vipc shard` writes (links, devices, names that climb out, repeats), and no header can
# make the reader hold more than one member of MAX_MEMBER_BYTES (far above a raw sample's
# images: 24 views x 4 x 224^2 bytes is 4.8 MB) or a name record of MAX_NAME_BYTES.
MAX_MEMBER_BYTES = 1 << 30
MAX_NAME_BYTES = 1 << 16
_KINDS = {b"1": "a hard link", b"2": "a symbolic link", b"K": "a link", b"3": "a device",
          b"4": "a device", b"6": "a FIFO"}
_PASSED = (b"5", b"g")  # folders and global pax headers hold no payload of a sample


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
    return ShardError(f"{url}: sample {key}: member {name!r} (at byte {at}) refused: {why}")


def iter_tar(stream, url: str):
    """Samples ({field: bytes, "__key__": key}) of a tar stream, grouped by key (module
    docstring). Member ``<dir>/<stem>.<suffix>`` has key ``<dir>/<stem>`` and field
    ``<suffix>`` (WebDataset's rule: the first dot).

    Raises:
        ShardError: the tar is truncated or a header is corrupt (names ``url``); a member is
            a link, a device, a FIFO or of another unknown type, has an absolute or ``..``
            name, repeats a member of its sample or a key seen before, or is larger than
            ``MAX_MEMBER_BYTES`` (names ``url``, the sample and the member).
    """
    current: dict = {}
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
        kind = header[156:157]
        limit = MAX_NAME_BYTES if kind in (b"x", b"L", b"g") else MAX_MEMBER_BYTES
        if size > limit:
            raise ShardError(f"{url}: member at byte {offset} claims {size} bytes (more than "
                             f"{limit})")
        payload = _read_exact(stream, size)
        pad = _read_exact(stream, -size % BLOCK)
        if len(payload) < size or len(pad) < -size % BLOCK:
            raise ShardError(f"{url}: truncated shard (member at byte {offset} cut short)")
        at = offset
        offset += BLOCK + size + len(pad)
        if kind == b"x":
            long_name = _pax_path(payload)
            continue
        if kind == b"L":
            long_name = payload.rstrip(b"\0").decode("utf-8", "replace")
            continue
        name = long_name
        long_name = None
        if name is None:
            name = header[:100].rstrip(b"\0").decode("utf-8", "replace")
            if header[257:262] == b"ustar" and header[345:500].strip(b"\0"):
                name = header[345:500].rstrip(b"\0").decode("utf-8", "replace") + "/" + name
        prefix, _, base = name.rpartition("/")
        stem, dot, suffix = base.partition(".")
        key = f"{prefix}/{stem}" if prefix else stem
        if kind in _PASSED:
            continue
        if kind not in (b"0", b"\0", b"7"):
            raise _refused(url, key, name, at, _KINDS.get(kind, f"member type {kind!r}"))
        if name[:1] == "/" or ("." in name and ".." in name.split("/")) or "\0" in name:
            raise _refused(url, key, name, at, "an absolute or '..' name")
        if not dot:
            continue
        if current and current["__key__"] != key:
            seen.add(current["__key__"])
            yield current
            current = {}
        if key in seen:
            raise _refused(url, key, name, at, "a duplicate key (its sample appeared before)")
        if suffix in current:
            raise _refused(url, key, name, at, "a duplicate member")
        current["__key__"] = key
        current[suffix] = payload
    if current:
        yield current
