"""Which shards, and which of their samples, each reader takes (rank x DataLoader worker).

A shard list comes from a manifest (:func:`shards_from_manifest`: URLs, counts, size and sha256,
optionally only some categories) or is given as URLs. Per epoch it is permuted (seed, epoch) and
laid end to end; the S = world_size x num_workers readers each take a contiguous 1/S of its
samples (:func:`reader_segments`), so a reader reads only the shards its range covers, at most
two of them partly, and ranks and workers see disjoint objects, whatever the number of shards.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from .. import layout
from ..storage.locations import shard_location
from ..storage.manifest import read_manifest
from ..storage.read_config import ReadConfig


@dataclass(frozen=True)
class ShardInfo:
    """One shard: a URL (path, ``file://``, ``http(s)://``, an fsspec scheme, ``pipe:``), its
    counts if known, and the manifest's size and sha256 (checked as it streams) if known."""

    url: str
    samples: int | None = None
    pairs: int | None = None
    bytes: int | None = None
    sha256: str | None = None


def shards_from_manifest(path, shard_url: str | None = None,
                         keep: frozenset | None = None, manifest: dict | None = None,
                         read: ReadConfig | None = None) -> list[ShardInfo]:
    """Shards of a ``<split>.json`` manifest (a local path or any URL, see
    :mod:`vipcdata.storage.fetch`).

    Args:
        shard_url: template for the shard URLs, e.g. ``pipe:aws s3 cp s3://b/vipc/{name} -``;
            default: next to the manifest (relative to its URL). Either way the manifest's
            names pass :func:`vipcdata.storage.locations.shard_location`'s trust rule.
        keep: synsets to keep: counts are those of the kept samples, shards without any left
            out (never fetched).
        manifest: the manifest already read from ``path`` (not read again).
        read: retries for reading the manifest, and whether it may name shards outside its
            folder (``allow_foreign_shards``).
    """
    read = read or ReadConfig()
    m = manifest if manifest is not None else read_manifest(path, read)
    if keep is not None:
        layout.missing_categories(keep, m["categories"], str(path))
    base = str(path)
    out = []
    for rec in m["shardlist"]:
        url = shard_location(base, rec["url"], read.allow_foreign_shards, shard_url)
        check = dict(bytes=rec.get("bytes"), sha256=rec.get("sha256"))
        if keep is None:
            out.append(ShardInfo(url, rec["nsamples"], rec.get("pairs"), **check))
            continue
        kept = [c for syn, c in rec["categories"].items() if syn in keep]
        if kept:
            out.append(ShardInfo(url, sum(c[0] for c in kept), sum(c[1] for c in kept),
                                 **check))
    return out


def reader_segments(shards: list[ShardInfo], order, reader: int, readers: int,
                    wrap: bool = True):
    """The samples of one reader (of S = ranks x workers): [(shard index, start, stop)] over
    the shards laid end to end in ``order``, reader k taking samples [k M / S, (k + 1) M / S).
    With fewer samples than readers, reader k takes sample k mod M when ``wrap`` (exact mode
    needs data in every reader), else sample k for k < M and nothing for the other readers
    (every sample exactly once)."""
    counts = [shards[j].samples for j in order]
    total = sum(counts)
    if total == 0 or (not wrap and reader >= total):
        return []
    if total < readers:
        lo = reader % total
        hi = lo + 1
    else:
        lo, hi = reader * total // readers, (reader + 1) * total // readers
    segs, pos = [], 0
    for j, n in zip(order, counts):
        a, b = max(lo, pos), min(hi, pos + n)
        if a < b:
            segs.append((j, a - pos, b - pos))
        pos += n
    return segs


def dist_info(rank: int | None = None, world_size: int | None = None) -> tuple[int, int]:
    """(rank, world size): explicit values, else torch.distributed, else RANK / WORLD_SIZE."""
    if rank is not None and world_size is not None:
        return rank, world_size
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
