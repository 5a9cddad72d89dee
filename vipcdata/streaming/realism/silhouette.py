"""The paper's silhouette: the image thresholded, in place of the stored one."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from ..pair_kernels import brightest_at_least


@dataclass
class ThresholdSilhouette:
    """The paper's silhouette: the image binarised (any channel above ``threshold``), for the
    rendering loss. On black backgrounds it is the object; with backgrounds or occluders on it
    is not (which is what this is for: seeing what that does)."""

    threshold: float = 0.0

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        sil = (batch["image"].amax(dim=1, keepdim=True) > self.threshold).to(
            batch["silhouette"].dtype)
        return {**batch, "silhouette": sil}

    def of_uint8(self, image: np.ndarray) -> np.ndarray:
        """(3, S, S) uint8 image -> (S, S) uint8 {0, 1}: the levels whose float value
        (level / 255) is above the threshold."""
        level = _first_level_above(self.threshold)
        if level is None:
            return np.zeros(image.shape[1:], np.uint8)
        return brightest_at_least(image, level)


@functools.lru_cache(maxsize=16)
def _first_level_above(threshold: float) -> int | None:
    """The lowest uint8 level whose float value (level / 255, float32) is above ``threshold``,
    or None."""
    above = np.arange(256, dtype=np.float32) / np.float32(255) > threshold
    return int(np.argmax(above)) if above.any() else None
