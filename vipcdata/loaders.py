"""Public loader API under its stable name; implemented in :mod:`vipcdata.streaming.stream`
(the shard stream), :mod:`vipcdata.streaming.shardlist` (shard lists),
:mod:`vipcdata.streaming.hdf5_dataset` (HDF5), :mod:`vipcdata.streaming.transport` (shared
memory) and :mod:`vipcdata.streaming.loaders` (the loader factory)."""

from .streaming.hdf5_dataset import HDF5Pairs
from .streaming.loaders import PairLoader, make_loader
from .streaming.shardlist import shards_from_manifest
from .streaming.stream import ShardStream, StreamConfig
from .streaming.transport import shared_memory_free

__all__ = ["HDF5Pairs", "PairLoader", "ShardStream", "StreamConfig", "make_loader",
           "shards_from_manifest", "shared_memory_free"]
