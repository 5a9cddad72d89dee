"""The error of every shard read: listing a manifest, fetching, parsing a tar."""


class ShardError(ValueError):
    """A shard is missing, truncated or corrupt (the message names it)."""
