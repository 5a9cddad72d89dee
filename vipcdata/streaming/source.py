"""A stream from what a user names on a command line: a split manifest, a folder holding one, a URL,
or shard URLs without a manifest.

The name is resolved by :func:`vipcdata.storage.locations.resolve_source`; a manifest gives
counts (so ``exact`` and ``once`` epochs), bare shard URLs only allow ``resampled`` streaming with
a set number of batches per epoch. Every refusal is a :class:`SourceError` naming the argument at fault, so a
command line can report it against its own option.
"""

from __future__ import annotations

import dataclasses

from ..storage.errors import ShardError
from ..storage.locations import resolve_source
from ..storage.read_config import ReadConfig
from .stream import ShardStream, StreamConfig


class SourceError(ValueError):
    """A source that cannot be streamed as asked.

    ``argument`` names what is at fault: ``"source"`` (the name itself: missing, unreadable, not
    a manifest of ours), ``"epoch_batches"`` (a batch count given or missing), ``"cache_size"``, or
    None (the options together).
    """

    def __init__(self, message: str, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


def read_config(cache_dir: str | None = None, cache_gb: float = ReadConfig.cache_bytes / 1e9,
                allow_foreign_shards: bool = ReadConfig.allow_foreign_shards) -> ReadConfig:
    """The :class:`ReadConfig` of a local cache of remote shards at ``cache_dir`` holding at most
    ``cache_gb`` gigabytes, and whether a manifest may name shards outside its folder
    (``allow_foreign_shards``, :func:`vipcdata.storage.locations.shard_location`); the other read
    options at their defaults."""
    if cache_gb <= 0:
        raise SourceError("must be > 0", "cache_size")
    return ReadConfig(cache_dir=cache_dir, cache_bytes=int(cache_gb * 1e9),
                      allow_foreign_shards=allow_foreign_shards)


def open_stream(source: str, split: str, config: StreamConfig) -> ShardStream:
    """A :class:`ShardStream` over ``source`` (a manifest, a folder holding ``<split>.json``, a URL
    of either, or shard URLs / a brace pattern).

    Shard URLs without a manifest are streamed in ``resampled`` mode whatever ``config.mode``
    says (there are no counts to split an ``exact`` epoch by); they need
    ``config.epoch_batches`` and refuse ``once``. A manifest refuses ``epoch_batches``: its epoch
    is one pass over its pairs.

    Raises:
        SourceError: naming the argument at fault.
    """
    try:
        resolved = resolve_source(source, split)
    except ValueError as e:
        raise SourceError(str(e), "source") from None
    manifest = isinstance(resolved, str)
    if manifest and config.epoch_batches:
        raise SourceError("a batch count per epoch is for shard URLs without a manifest; with a "
                          "manifest an epoch is one pass over its pairs", "epoch_batches")
    if not manifest and config.mode == "once":
        raise SourceError(f"{source!r} names shard files without a manifest: reading each pair "
                          "once needs the counts of the manifest (<split>.json; a local path or "
                          "a URL)", "source")
    if not manifest and config.mode != "resampled":
        if not config.epoch_batches:
            raise SourceError("shard URLs without a manifest stream endlessly: give a batch "
                              "count per epoch, or the manifest", "epoch_batches")
        config = dataclasses.replace(config, mode="resampled")
    try:
        return ShardStream(resolved, config)
    except ShardError as e:  # a manifest unreadable, missing, not ours
        raise SourceError(str(e), "source") from None
    except ValueError as e:
        raise SourceError(str(e)) from None
