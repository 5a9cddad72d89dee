"""What the realism transforms and their fused path share: uniform draws, colours as uint8
levels, pixel centre coordinates."""

from __future__ import annotations

import functools

import numpy as np
import torch


def uniform(lo_hi, shape, generator) -> torch.Tensor:
    """``shape`` float32 draws, uniform in [lo, hi) (``lo_hi``), from ``generator``."""
    lo, hi = lo_hi
    return lo + (hi - lo) * torch.rand(shape, generator=generator)


def to_levels(colour: np.ndarray) -> np.ndarray:
    """(3,) float32 in [0, 1] -> (3,) uint8: the nearest levels (ties to even, as torch.round)."""
    return np.rint(colour * np.float32(255)).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def pixel_centres(size: int) -> np.ndarray:
    """(size,) float32 pixel centres from -1 to 1 (torch.linspace's)."""
    return torch.linspace(-1, 1, size).numpy()
