"""The errors of reading: a shard (listing a manifest, fetching, parsing a tar) and a sample
(its fields and payloads)."""


class ShardError(ValueError):
    """A shard is missing, truncated or corrupt (the message names it)."""


class SampleError(ValueError):
    """A sample lacks a field or holds an undecodable payload (message names both)."""


def shown(value, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: a value from a manifest or a shard as an
    error message quotes it, one line (repr escapes newlines) of bounded length whatever the
    file holds."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."
