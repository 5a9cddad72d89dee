"""Public pairing API under its stable name; implemented in :mod:`vipcdata.streaming.pairs`
(pairing), :mod:`vipcdata.streaming.collate` (batches) and :mod:`vipcdata.streaming.contract`
(transport batches -> the contract)."""

from .streaming.collate import collate_pairs
from .streaming.contract import to_float
from .streaming.pairs import PairConfig, expand

__all__ = ["PairConfig", "collate_pairs", "expand", "to_float"]
