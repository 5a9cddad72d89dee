"""Where a name points: a local path or a URL, a manifest's shard entries, ``xmfnet --shards``.

Where: a local path or ``file://``; ``http(s)://``; any other ``scheme://`` through fsspec
(``s3://``, ``gs://``, ``az://``, ``memory://``: the user's backend, the ``s3``, ``gcs``,
``azure`` extras). Shard names in a manifest resolve relative to it (:func:`join_url`).

Trust (docs/CLUSTER.md, "Shards from someone else"): a manifest is data its publisher wrote, so
:func:`shard_location` is the one place its shard names become locations. A name must be
relative to the manifest and stay inside its folder (so on the same scheme and host); ``pipe:``
commands, absolute paths, other schemes or hosts and ``..`` that climbs out are refused in one
line naming the entry, unless ``ReadConfig.allow_foreign_shards``. ``pipe:`` stays available
for what the user names (``--shards``, a ``shard_url`` template).
"""

from __future__ import annotations

import os
import re
import urllib.parse
from pathlib import Path

from .errors import ShardError, shown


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
