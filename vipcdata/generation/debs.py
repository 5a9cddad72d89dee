"""Debian packages as data: fetch a ``.deb`` with apt, read its files without installing it.

A ``.deb`` is an ``ar`` archive holding ``debian-binary``, ``control.tar.*`` and ``data.tar.*``;
the files a package installs are in ``data.tar.*``. Reading it here needs no root, no dpkg and no
unpacking of parts nobody uses.
"""

from __future__ import annotations

import shutil
import subprocess
import tarfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from ..layout import sha256_file


class DebError(ValueError):
    """A package that cannot be fetched or read; the message names it."""


@dataclass(frozen=True)
class DebFile:
    """A fetched package: its file, its version (from the file name) and its sha256."""

    package: str
    version: str
    path: Path
    sha256: str


def _version_from_name(path: Path) -> str:
    # apt names files <package>_<version with ':' as %3a>_<arch>.deb
    parts = path.name.removesuffix(".deb").split("_")
    return parts[1].replace("%3a", ":") if len(parts) >= 3 else "unknown"


def fetch_deb(package: str, folder: Path) -> DebFile:
    """The newest ``<package>_*.deb`` in ``folder``, downloading it with ``apt-get download``
    when there is none. Raises :class:`DebError` when apt cannot provide it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    found = sorted(folder.glob(f"{package}_*.deb"))
    if not found:
        if shutil.which("apt-get") is None:
            raise DebError(f"{package}: no {package}_*.deb in {folder}, and no apt-get to "
                           f"download it (put the .deb there by hand)")
        done = subprocess.run(["apt-get", "download", package], cwd=folder,
                              capture_output=True, text=True)
        found = sorted(folder.glob(f"{package}_*.deb"))
        if done.returncode != 0 or not found:
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            raise DebError(f"{package}: apt-get download failed ({last}); run 'apt-get update' "
                           f"first, or put the .deb in {folder}")
    path = found[-1]
    return DebFile(package, _version_from_name(path), path, sha256_file(path))


def _ar_members(path: Path):
    """(name, offset, size) of each member of an ``ar`` archive."""
    with open(path, "rb") as f:
        if f.read(8) != b"!<arch>\n":
            raise DebError(f"{path}: not a .deb (no ar signature)")
        while True:
            header = f.read(60)
            if not header:
                return
            if len(header) < 60 or header[58:60] != b"`\n":
                raise DebError(f"{path}: truncated or corrupt ar header")
            name = header[:16].decode("ascii", "replace").strip().rstrip("/")
            size = int(header[48:58].decode("ascii").strip() or 0)
            yield name, f.tell(), size
            f.seek(size + (size & 1), 1)  # members are 2-byte aligned


def extract_data(deb: Path, dest: Path, prefixes: tuple[str, ...]) -> list[Path]:
    """Extract the regular files of ``deb``'s data archive whose paths start with one of
    ``prefixes`` (package paths without the leading ``./``) under ``dest``; returns them.

    Links, devices and names that would leave ``dest`` are skipped (tarfile's ``data`` filter
    refuses them), so a package can only ever write inside ``dest``.
    """
    deb, dest = Path(deb), Path(dest)
    for name, offset, size in _ar_members(deb):
        if name.startswith("data.tar"):
            break
    else:
        raise DebError(f"{deb}: no data.tar member")
    if not name.endswith((".tar", ".xz", ".gz", ".bz2")):
        raise DebError(f"{deb}: {name}: compression this Python cannot read")
    out = []
    with open(deb, "rb") as f:
        f.seek(offset)
        with tarfile.open(fileobj=_Window(f, size), mode="r|*") as tar:
            for member in tar:
                rel = str(PurePosixPath(member.name.removeprefix("./")))
                if not member.isfile() or not rel.startswith(prefixes):
                    continue
                tar.extract(member, dest, filter="data")
                out.append(dest / rel)
    return out


class _Window:
    """A read-only view of ``size`` bytes of an open file from its current position."""

    def __init__(self, f, size: int):
        self._f, self._left = f, size

    def read(self, n: int = -1) -> bytes:
        n = self._left if n is None or n < 0 else min(n, self._left)
        data = self._f.read(n)
        self._left -= len(data)
        return data
