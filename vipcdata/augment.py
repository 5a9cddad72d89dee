"""Public augmentation API under its stable name; implemented in
:mod:`vipcdata.streaming.augment`."""

from .streaming.augment import Mixup, RangeImageResample, Resample

__all__ = ["Mixup", "RangeImageResample", "Resample"]
