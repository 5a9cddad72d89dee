"""Image realism for training and evaluation: backgrounds, lighting, occluders, calibration error,
and the image-thresholded silhouette of the paper.

Each transform runs two ways, drawing the same random numbers in the same order (``draw``):

* as a batch transform ``t(batch, generator) -> batch`` (the :class:`vipcdata.loaders.StreamConfig`
  ``transforms`` contract, float32 batches): the reference, and what a stream runs for a
  realism transform placed after another kind (e.g. after :class:`vipcdata.augment.Mixup`);
* inside :func:`vipcdata.streaming.collate.collate_pairs` through :class:`PairRealism`
  (:mod:`vipcdata.streaming.realism.fused`), on each pair's uint8 image as it is composited
  (lighting and background in the same compiled pass, the rest while the image is in cache),
  which is what a stream runs for the realism transforms at the head of its list: no float32
  passes over the batch (docs/BENCHMARKS.md), and with realism alone the stream can send uint8
  images. The two agree to within uint8 rounding (tests/vipcdata/test_realism.py).

Seeded by the stream. They change what the network sees and leave the data's truth alone:
``silhouette`` stays the stored (rendered) one unless :class:`ThresholdSilhouette` replaces it,
and the cameras the rendering loss uses are perturbed only by :class:`CalibrationError`.

The foreground is the stored silhouette (exact ray casting): images arrive composited on black,
so ``min(image + background * (1 - silhouette), 1)`` puts a background behind the object (edge
pixels keep their rendered colour).

One module per transform (backgrounds, lighting, occluders, calibration, silhouette), the fused
path in ``fused``; :func:`realism_transforms` builds a list from names (``--realism``).
"""

from __future__ import annotations

from .backgrounds import BACKGROUND_KINDS, Backgrounds
from .calibration import CalibrationError
from .fused import PAIR_TRANSFORMS, PairRealism
from .lighting import Lighting
from .occluders import Occluders
from .silhouette import ThresholdSilhouette

__all__ = ["BACKGROUND_KINDS", "PAIR_TRANSFORMS", "Backgrounds", "CalibrationError", "Lighting",
           "Occluders", "PairRealism", "ThresholdSilhouette", "realism_transforms"]


def realism_transforms(spec: str, folder: str | None = None) -> tuple:
    """Comma-separated names -> transforms in a fixed order (lighting before the background,
    occluders over both): ``none``, ``lighting``, ``backgrounds`` (procedural textures, or
    ``folder``'s images), ``solid``, ``occluders``, ``calibration``, ``all``."""
    names = {n.strip() for n in spec.split(",") if n.strip()} - {"none"}
    if "all" in names:
        names = (names - {"all"}) | {"lighting", "backgrounds", "occluders", "calibration"}
    known = {"lighting", "backgrounds", "solid", "occluders", "calibration"}
    if names - known:
        raise ValueError(f"unknown realism {sorted(names - known)}; choose from "
                         f"{sorted(known | {'all', 'none'})}")
    out = []
    if "lighting" in names:
        out.append(Lighting())
    if "backgrounds" in names:
        out.append(Backgrounds("images", folder) if folder else Backgrounds("texture"))
    if "solid" in names:
        out.append(Backgrounds("solid"))
    if "occluders" in names:
        out.append(Occluders())
    if "calibration" in names:
        out.append(CalibrationError())
    return tuple(out)
