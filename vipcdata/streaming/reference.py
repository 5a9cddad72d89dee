"""A file-by-file reader of a ShapeNet-ViPC tree that works the way the reference loaders do.

Per (object, view) list item: pickle the partial of the listed view and the GT of a random view,
open that view's PNG with PIL (resize to 224, drop alpha, ``/ 255``), parse
``rendering_metadata.txt``, rotate the partial into the image view's frame, normalise both by the
GT, repeat the partial up to 3,500 points. It is the baseline of ``tools/bench/loader.py`` and a
cross-check of ``PairConfig.reference()``; the sharded loaders are the fast path.
Pickles are read through :func:`vipcdata.layout.read_dat` (numpy arrays only).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from .. import layout
from ..cameras import rot_x, rot_y
from .pairs import REFERENCE_POINTS, derive_seed


def _rotate_x(points: np.ndarray, theta: float) -> np.ndarray:
    return points @ rot_x(theta).T


def _rotate_y(points: np.ndarray, theta: float) -> np.ndarray:
    return points @ rot_y(theta).T


class ReferenceTreeDataset(Dataset):
    """Map-style (image, partial, GT) items read file by file.

    Args:
        root: dataset root. items: [(ObjectKey, view)] (e.g. :func:`vipcdata.layout.read_list`).
        points: the partial is repeated up to this many points (the reference: 3,500).
        seed: the random image view of item k is drawn from (seed, epoch, k).
        image_size: images of another size are resized to it (the reference: 224).
    Items:
        dict: image (3, S, S) float32 in [0, 1], partial (points, 3), gt (P, 3) float32,
        view_partial, view_image.
    """

    def __init__(self, root, items, points: int = REFERENCE_POINTS, seed: int = 0,
                 image_size: int = 224):
        self.root, self.items, self.points, self.seed = Path(root), list(items), points, seed
        self.image_size = image_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> dict:
        key, p = self.items[k]
        views = len(self._metadata(key))
        return self.pair(key, p, int(np.random.default_rng(
            derive_seed(self.seed, self.epoch, k)).integers(views)))

    def _metadata(self, key) -> np.ndarray:
        return np.loadtxt(layout.rendering_dir(self.root, key) / "rendering_metadata.txt",
                          ndmin=2)

    def pair(self, key, p: int, i: int) -> dict:
        """The item for partial view ``p`` and image view ``i`` of object ``key``."""
        from PIL import Image

        meta = self._metadata(key)
        img = Image.open(layout.image_path(self.root, key, i))
        size = (self.image_size, self.image_size)
        if img.size != size:
            img = img.resize(size, Image.BILINEAR)
        image = torch.from_numpy(np.array(img, np.uint8)).permute(2, 0, 1).float().div(255)[:3]
        gt = layout.read_dat(layout.gt_path(self.root, key, i))
        part = layout.read_dat(layout.partial_path(self.root, key, p))
        if len(part) < self.points:
            part = np.repeat(part, self.points // len(part) + 1, axis=0)[:self.points]
        az_p, el_p = math.radians(meta[p, 0]), math.radians(meta[p, 1])
        az_i, el_i = math.radians(meta[i, 0]), math.radians(meta[i, 1])
        part = _rotate_y(_rotate_x(part, -el_p), math.pi + az_p)
        part = _rotate_x(_rotate_y(part, math.pi - az_i), el_i)
        mean = gt.mean(axis=0)
        gt = gt - mean
        scale = np.max(np.sqrt(np.sum(gt ** 2, axis=-1)))
        gt = gt / scale
        part = (part - mean) / scale
        return {"image": image, "partial": torch.from_numpy(part).float(),
                "gt": torch.from_numpy(gt).float(), "view_partial": p, "view_image": i}
