"""The error of every shard read: listing a manifest, fetching, parsing a tar."""


class ShardError(ValueError):
    """A shard is missing, truncated or corrupt (the message names it)."""


def shown(value, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: a value from a manifest or a shard as an
    error message quotes it, one line (repr escapes newlines) of bounded length whatever the
    file holds."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."
