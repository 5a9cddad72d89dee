"""Which local files are known to hold the bytes of a digest, so that a shard is hashed once per
machine and file version rather than once per process.

A *version* of a file is its absolute path, device, inode, size, modification and change times
(``os.stat``), with the sha256 its bytes were found to have. Writing to a file changes its
change time, which no user call can set back, so a file whose version is unchanged still holds
the bytes that were hashed (the rule make and git's index rely on). Versions are remembered in
this process and, so that other processes (DataLoader workers, the ranks of a node, later
runs) find them, as one small record file per (path, digest) under :func:`record_dir`.

A file changed within the same tick of the filesystem's clock as the version was taken keeps
its times, so a version taken less than ``RACY_SECONDS`` after the file's change time is not
trusted (git calls these entries racy): such a file is hashed again on its next read, and
recorded then.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from pathlib import Path

RACY_SECONDS = 2.0  # above the coarsest timestamp granularity of common filesystems (1-2 s)
ENV = "VIPC_VERIFIED_DIR"  # "" or "off": remember in this process only

_SEEN: set = set()  # versions verified or recorded in this process


def record_dir() -> Path | None:
    """Where verified versions are recorded: ``$VIPC_VERIFIED_DIR``, else
    ``$XDG_CACHE_HOME/vipc-toolkit/verified`` (``~/.cache`` without it); None when disabled."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "off") else Path(value)
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "vipc-toolkit" / "verified"


def version(path, sha256: str) -> tuple:
    """The version of the file at ``path`` said to hold bytes of digest ``sha256``.

    Raises:
        OSError: the file cannot be stat'ed.
    """
    st = os.stat(path)
    return (os.path.abspath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns,
            st.st_ctime_ns, sha256)


def _record(ver: tuple) -> Path | None:
    root = record_dir()
    if root is None:
        return None
    name = hashlib.sha256(f"{ver[0]}\0{ver[-1]}".encode()).hexdigest()[:40]
    return root / name[:2] / name


def _stat_fields(ver: tuple) -> str:
    return " ".join(str(v) for v in ver[1:6])


def _settled(ver: tuple, taken_ns: int) -> bool:
    return taken_ns - ver[5] >= RACY_SECONDS * 1e9


def known(ver: tuple) -> bool:
    """Whether ``ver`` was verified before, here or by another process (and is not racy)."""
    if ver in _SEEN:
        return True
    record = _record(ver)
    if record is None:
        return False
    try:
        fields, taken = record.read_text().rsplit(" ", 1)
        if fields != _stat_fields(ver) or not _settled(ver, int(taken)):
            return False
    except (OSError, ValueError):
        return False
    _SEEN.add(ver)
    return True


def remember(ver: tuple) -> None:
    """Record ``ver`` as verified: its bytes were just hashed to its digest. A racy version
    (module doc) is not recorded. A record that cannot be written (a read-only home) only
    costs a hash in other processes."""
    taken = time.time_ns()
    if not _settled(ver, taken):
        return
    _SEEN.add(ver)
    record = _record(ver)
    if record is None:
        return
    try:
        record.parent.mkdir(parents=True, exist_ok=True)
        tmp = record.with_name(f".{record.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(f"{_stat_fields(ver)} {taken}")
        os.replace(tmp, record)  # readers see the old record or the new, never half of one
    except OSError:
        pass


def remember_file(path, sha256: str) -> None:
    """:func:`remember` the file at ``path`` as it is now (a writer that hashed what it wrote)."""
    try:
        remember(version(path, sha256))
    except OSError:
        pass


def forget_all() -> None:
    """Forget the versions this process knows (the records of other processes stay): for
    benchmarks of the first verifying read."""
    _SEEN.clear()
