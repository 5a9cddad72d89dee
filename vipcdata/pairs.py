"""Public pairing API under its stable name; implemented in :mod:`vipcdata.streaming.pairs`."""

from .streaming.pairs import PairConfig, collate_pairs, expand, to_float

__all__ = ["PairConfig", "collate_pairs", "expand", "to_float"]
