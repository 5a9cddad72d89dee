"""A map-style dataset of training pairs over one HDF5 split file (``vipc shard --formats hdf5``).
"""

from __future__ import annotations

import json

import torch
from torch.utils.data import Dataset

from ..storage.hdf5 import HDF5Objects
from .collate import collate_pairs
from .pairs import PairConfig, check_depth, derive_seed, expand


class HDF5Pairs(Dataset):
    """Map-style training pairs from one ``<split>.h5``: item k is (object, listed view) number k
    with the same pairing and output as :class:`vipcdata.streaming.stream.ShardStream`; use
    :func:`vipcdata.streaming.loaders.make_loader` (it passes :meth:`collate`).

    Randomness (image view, resampling) is drawn from (seed, epoch, object, view), so an item is
    the same whatever worker reads it; :meth:`set_epoch` changes it.
    """

    def __init__(self, path, pairs: PairConfig = PairConfig(), seed: int = 0):
        self.objects = HDF5Objects(path)
        check_depth(json.loads(self.objects.attrs["config"]), path, pairs)
        self.pairs = pairs
        self.seed = seed
        self._state = torch.zeros(1, dtype=torch.int64).share_memory_()  # seen by workers
        self.index = [(o, v) for o, views in enumerate(self.objects.listed_views)
                      for v in views]

    @property
    def epoch(self) -> int:
        return int(self._state[0])

    def set_epoch(self, epoch: int) -> None:
        self._state[0] = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict:
        o, p = self.index[k]
        sample = self.objects[o]
        spec, = expand(sample, self.pairs, derive_seed(self.seed, self.epoch, 0, sample.key),
                       only=p)
        return spec.make()

    def collate(self, pairs: list[dict]) -> dict:
        """Contract batch of items (pass as ``collate_fn`` to a DataLoader of your own)."""
        return collate_pairs(pairs, self.pairs)
