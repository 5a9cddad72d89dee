"""How shards and manifests are read: verification, retries, the cache, the trust rule's switch.

One frozen :class:`ReadConfig` travels from the command line (``xmfnet --retries``, ...) or
``StreamConfig.read`` to every reader: :func:`vipcdata.storage.fetch.open_shard`, the
:class:`vipcdata.storage.remote_reader.RemoteReader` it opens, the cache it keeps and the
manifest's :func:`vipcdata.storage.locations.shard_location`.
"""

from __future__ import annotations

from dataclasses import dataclass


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
