"""Shards straight to object storage: ``vipc shard --out s3://bucket/shards`` (any fsspec URL).

The shards are made as usual in a local staging folder (so a rerun resumes exactly as a local
one does), and each file goes up as soon as it is complete; a split's manifest goes up last,
once every file it lists is there with its size, so a reader that finds a manifest finds its
shards. Uploads are idempotent: a file already at the destination with the same size is not
sent again, so a rerun after a crash sends only what is missing. The backend is the user's
fsspec implementation (s3fs, gcsfs, adlfs, ...); nothing here depends on one.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def is_url(out) -> bool:
    """``out`` names an fsspec location (``scheme://...``) rather than a local folder."""
    return "://" in str(out)


class RemoteOutput:
    """An fsspec destination with a local staging folder.

    Args:
        url: the destination folder, e.g. ``s3://bucket/shards``, ``memory://x``, ``file:///d``.
        staging: local folder where the shards are made (default
            ``~/.cache/vipc/staging/<hash of url>``: the same URL resumes in the same place).
    """

    def __init__(self, url: str, staging=None):
        try:
            import fsspec

            self.fs, self.root = fsspec.core.url_to_fs(url.rstrip("/"))
        except (ImportError, ValueError) as e:  # unknown protocol, backend not installed
            raise ValueError(f"{url}: cannot open this location ({e})") from None
        self.url = url.rstrip("/")
        digest = hashlib.sha256(self.url.encode()).hexdigest()[:16]
        self.staging = Path(staging) if staging else \
            Path.home() / ".cache" / "vipc" / "staging" / digest
        self.fs.makedirs(self.root, exist_ok=True)

    def _dest(self, name: str) -> str:
        return f"{self.root}/{name}"

    def upload(self, path: Path) -> None:
        """Send one finished file (skipped when the destination has it with the same size)."""
        dest, size = self._dest(path.name), path.stat().st_size
        try:
            if self.fs.exists(dest) and self.fs.size(dest) == size:
                return
            self.fs.put_file(str(path), dest)
        except OSError as e:
            raise OSError(f"{path.name} -> {self.url}: upload failed ({e})") from None

    def commit_split(self, split: str) -> None:
        """Make sure every file of ``split``'s manifest is up, then send the manifest."""
        manifest_path = self.staging / f"{split}.json"
        manifest = json.loads(manifest_path.read_text())
        for rec in manifest["shardlist"]:
            self.upload(self.staging / rec["url"])
        if manifest.get("hdf5"):
            self.upload(self.staging / manifest["hdf5"])
        self.fs.put_file(str(manifest_path), self._dest(manifest_path.name))  # the commit
