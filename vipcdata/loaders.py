"""Public loader API under its stable name; implemented in :mod:`vipcdata.streaming.loaders`."""

from .streaming.loaders import (
                                HDF5Pairs,
                                PairLoader,
                                ShardStream,
                                StreamConfig,
                                make_loader,
                                shards_from_manifest,
                                shared_memory_free,
)

__all__ = ["HDF5Pairs", "PairLoader", "ShardStream", "StreamConfig", "make_loader",
           "shards_from_manifest", "shared_memory_free"]
