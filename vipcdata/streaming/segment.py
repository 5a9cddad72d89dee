"""One reader's range of one shard: its raw tar samples, verified against the manifest.

The read stage of :class:`vipcdata.streaming.stream.ShardStream`: which range each reader takes
is :mod:`vipcdata.streaming.shardlist`'s; opening, retries and hashing are
:func:`vipcdata.storage.fetch.open_shard`'s.
"""

from __future__ import annotations

from ..storage.errors import ShardError
from ..storage.fetch import open_shard
from ..storage.read_config import ReadConfig
from ..storage.schema import key_synset
from ..storage.tar_reader import iter_tar
from .shardlist import ShardInfo


def read_segment(info: ShardInfo, start: int = 0, stop: int | None = None,
                 keep: frozenset | None = None, read: ReadConfig = ReadConfig(),
                 hold: bool = False):
    """Raw samples [start, stop) of one shard (stop None: to the end); with ``keep``, of its
    samples of those synsets (the others are passed over undecoded). Opened by
    :func:`vipcdata.storage.fetch.open_shard`: a local file is memory-mapped (large payloads
    are views into the page cache), a remote one streamed with retries; the bytes are hashed
    as they pass and checked against the manifest's size and sha256 once the shard ends.

    A shard read to its end is verified before the generator finishes (its samples were
    already yielded: a stream that must not use unverified bytes passes ``hold``); one left
    early (``stop``) is verified by the reader whose range holds its end, unless ``hold``
    or the cache needs its whole bytes: then the rest is read too.

    Args:
        hold: keep the samples back until the shard is verified (a shard that fails gives
            none).

    Raises:
        ShardError: missing, unreadable, truncated (fewer samples or bytes than the manifest
            says), corrupt (a bad tar header, a sha256 that differs).
    """
    # A range that ends inside the shard is checked by the reader whose range holds the end:
    # not hashed here unless held back or cached (both read the whole shard).
    partial = stop is not None and info.samples is not None and stop < info.samples
    stream = open_shard(info.url, info.bytes, None if partial and not hold and not
                        read.cache_dir else info.sha256, read)
    held = [] if hold and stream.verifies else None
    n = 0
    try:
        ended = True
        for sample in iter_tar(stream, info.url):
            if keep is not None and key_synset(sample["__key__"]) not in keep:
                continue
            if stop is not None and n >= stop:
                ended = False
                break
            if n >= start:
                if held is None:
                    yield sample
                else:
                    held.append(sample)
            n += 1
        else:
            expected = info.samples if stop is None else stop
            if expected is not None and n < expected:
                raise ShardError(f"{info.url}: ends after {n} samples, the manifest lists "
                                 f"{info.samples} (truncated?)")
        if ended or held is not None or stream.caching:
            stream.finish()
        if held:
            yield from held
    finally:
        stream.close()
