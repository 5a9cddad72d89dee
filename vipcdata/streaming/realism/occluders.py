"""Occluders: a random ellipse or rectangle in front of the object."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..occluder_kernel import occluder_shape
from .common import to_levels, uniform


def _occluder(sil: np.ndarray, box, fraction: float, centre: int, aspect: float, rect: bool,
              image: np.ndarray | None = None, levels: np.ndarray | None = None):
    """The occluder of :meth:`Occluders.draw`'s numbers over ``sil`` (S, S) uint8 {0, 1} with
    bounding box ``box`` (x, y, w, h): (row slice, column slice, mask (h', w') bool over those,
    covered share of the silhouette), compiled
    (:func:`vipcdata.streaming.occluder_kernel.occluder_shape`); ``image`` (3, S, S) uint8, if
    given, is painted with ``levels`` (3,) uint8 inside the shape."""
    r0, r1, c0, c1, mask, covered = occluder_shape(sil, *box, fraction, centre, aspect, rect,
                                                   image, levels)
    return slice(r0, r1), slice(c0, c1), mask.view(bool), covered


@dataclass
class Occluders:
    """A random ellipse or rectangle in front of the object, centred on one of its pixels,
    covering a drawn fraction of its silhouette (the size is that quantile of the pixels'
    distances in the shape's metric, so the fraction is met to one pixel), in a random colour.
    The stored silhouette is unchanged; ``occluded`` (B,) gives the fraction covered.

    Attributes:
        fraction: range of the covered share of the silhouette.
        p: probability per sample.
    """

    fraction: tuple[float, float] = (0.1, 0.3)
    p: float = 1.0

    def draw(self, silhouettes: np.ndarray, generator: torch.Generator) -> dict:
        """The random numbers of the samples of ``silhouettes`` (B of (S, S), nonzero inside):
        ``on`` (B,) bool (never on an empty silhouette), ``fraction`` (B,), ``centre`` (B,)
        int64 (which silhouette pixel, in row-major order), ``aspect`` (B,), ``rect`` (B,)
        bool, ``colour`` (B, 3)."""
        n = len(silhouettes)
        # cv2: faster than np.count_nonzero on uint8 masks
        area = torch.tensor([cv2.countNonZero(sil) for sil in silhouettes], dtype=torch.int64)
        on = (torch.rand(n, generator=generator) < self.p) & (area > 0)
        fraction = uniform(self.fraction, (n,), generator)
        centre = (torch.rand(n, generator=generator) * area).long()
        return {"on": on, "fraction": fraction,
                "centre": torch.minimum(centre, area - 1).clamp_(min=0),  # u area may round up
                "aspect": uniform((0.5, 2.0), (n,), generator),
                "rect": torch.rand(n, generator=generator) < 0.5,
                "colour": torch.rand(n, 3, generator=generator)}

    @staticmethod
    def _shape(sil: np.ndarray, box, drawn: dict, b: int, image=None, levels=None):
        return _occluder(sil, box, float(drawn["fraction"][b]), int(drawn["centre"][b]),
                         float(drawn["aspect"][b]), bool(drawn["rect"][b]), image, levels)

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img = batch["image"].clone()
        inside = (batch["silhouette"][:, 0] > 0.5).cpu().numpy().view(np.uint8)
        covered = torch.zeros(len(img))
        drawn = self.draw(inside, generator)
        for b in torch.nonzero(drawn["on"])[:, 0].tolist():
            rows, cols, mask, covered[b] = self._shape(inside[b], cv2.boundingRect(inside[b]),
                                                       drawn, b)
            colour = drawn["colour"][b].to(img.device, img.dtype)
            img[b, :, rows, cols][:, torch.from_numpy(mask).to(img.device)] = colour[:, None]
        return {**batch, "image": img, "occluded": covered}

    def paint(self, image: np.ndarray, sil: np.ndarray, box, drawn: dict, b: int) -> float:
        """Sample b's occluder on ``image`` (3, S, S) uint8 in place, over ``sil`` (S, S) uint8
        {0, 1} with bounding box ``box`` (``drawn``: :meth:`draw`'s, as numpy); returns the
        share of the silhouette covered."""
        if not drawn["on"][b]:
            return 0.0
        # Painted by the shape's own kernel: a mask-sized plane per channel and its masked copy
        # cost more (docs/BENCHMARKS.md)
        return self._shape(sil, box, drawn, b, image, to_levels(drawn["colour"][b]))[3]
