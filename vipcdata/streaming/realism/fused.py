"""The realism transforms inside collation: each pair's uint8 image composited and changed while
it is in cache, the leading lighting and background in one compiled pass."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ...images import blank_level, composite
from ..pair_kernels import compose_crop, packed_box
from .backgrounds import Backgrounds
from .calibration import CalibrationError
from .common import pixel_centres
from .lighting import Lighting
from .occluders import Occluders
from .silhouette import ThresholdSilhouette

PAIR_TRANSFORMS = (Lighting, Backgrounds, Occluders, CalibrationError, ThresholdSilhouette)


class PairRealism:
    """Realism transforms inside :func:`vipcdata.streaming.collate.collate_pairs`: each pair's
    uint8 image is composited and changed while it is in cache, the cameras once they are made.
    The random numbers are the batch transforms' (same ``generator``, same order), so the batch
    is theirs to within uint8 rounding.

    The usual start, :class:`Lighting` then :class:`Backgrounds` (either alone too) on an
    object composited on black, is one compiled pass over the stored crop
    (:func:`vipcdata.streaming.pair_kernels.compose_crop`) after the background's planes are
    written; anything else runs transform by transform on the composited image.

    collate_pairs calls :meth:`begin` with the batch's silhouettes, :meth:`paint` for each pair
    and :meth:`finish` with the batch's cameras.
    """

    def __init__(self, transforms, generator: torch.Generator):
        self.transforms, self.generator = tuple(transforms), generator
        self.drawn, self.occluded = [], None
        in_box = [isinstance(t, Occluders) for t in self.transforms]
        self._boxes = any(in_box)
        self._boxes_after = [any(in_box[k + 1:]) for k in range(len(in_box))]
        # The leading Lighting and Backgrounds the composition does (each optional, in order)
        head = list(self.transforms[:2])
        self._light = head.pop(0) if head and isinstance(head[0], Lighting) else None
        self._backdrop = head[0] if head and isinstance(head[0], Backgrounds) else None
        self._lead = (self._light is not None) + (self._backdrop is not None)
        self._opaque = None

    @staticmethod
    def handles(transforms) -> bool:
        """Whether every one of ``transforms`` (at least one) is a realism transform."""
        return bool(transforms) and PairRealism.leading(transforms) == len(transforms)

    @staticmethod
    def leading(transforms) -> int:
        """How many of ``transforms``, from the first, are realism transforms."""
        count = 0
        while count < len(transforms) and isinstance(transforms[count], PAIR_TRANSFORMS):
            count += 1
        return count

    def begin(self, silhouettes: list) -> None:
        """Draw every transform's numbers, in order; ``silhouettes``: B of (S, S) uint8
        {0, 1}."""
        n, self.drawn = len(silhouettes), []
        for t in self.transforms:
            if isinstance(t, ThresholdSilhouette):
                self.drawn.append(None)
            else:  # numpy: a pair's numbers are then read without torch's per-call overhead
                drawn = t.draw(silhouettes if isinstance(t, Occluders) else n, self.generator)
                self.drawn.append({k: v.numpy() if isinstance(v, torch.Tensor) else v
                                   for k, v in drawn.items()})
        if any(isinstance(t, Occluders) for t in self.transforms):
            self.occluded = np.zeros(n, np.float32)

    @property
    def replaces_silhouettes(self) -> bool:
        """Whether the loss's silhouettes are not the stored ones (they are packed anew)."""
        return any(isinstance(t, ThresholdSilhouette) for t in self.transforms)

    def paint(self, b: int, image: np.ndarray, silhouettes: list, planes: np.ndarray, at,
              background="black", bits: np.ndarray | None = None) -> None:
        """Composite pair b into ``image`` (3, S, S) uint8 and change it in place.

        Args:
            planes, at, background: the pair's stored crop (3|4, h, w) uint8 RGB(A), its
                corner (y0, x0) and the background it goes on, as
                :func:`vipcdata.images.composite` takes them.
            silhouettes: B of (S, S) uint8 {0, 1}, the masks and the loss's:
                ThresholdSilhouette replaces ``silhouettes[b]``.
            bits: ``np.packbits`` rows of ``silhouettes[b]`` when at hand (its box is then
                cheaper to find).
        """
        sil = silhouettes[b]
        (y0, x0), (channels, h, w) = at, planes.shape
        black = blank_level(channels, background) == 0
        laid = self._backdrop is not None and self.drawn[self._lead - 1]["on"][b]
        # The object's box: where occluders work, and a laid background must not show through
        # (from the packed rows when at hand: cheaper than cv2.boundingRect).
        box = None
        if self._boxes or laid:
            box = packed_box(bits, sil.shape[1]) if bits is not None else cv2.boundingRect(sil)
        done, content = 0, (x0, y0, w, h) if black else None
        if self._lead and black and (not laid or _inside(box, (x0, y0, w, h))):
            self._compose(b, image, sil, planes, at, background == "drop", laid)
            done = self._lead
            content = None if laid else content
        else:  # e.g. on white, or silhouette pixels outside the stored crop
            composite(planes, background, image, at=at)
        for k in range(done, len(self.transforms)):
            t, drawn = self.transforms[k], self.drawn[k]
            if isinstance(t, ThresholdSilhouette):
                sil = silhouettes[b] = t.of_uint8(image)
                box = cv2.boundingRect(sil) if self._boxes_after[k] else None
            elif isinstance(t, Occluders):
                self.occluded[b] = t.paint(image, sil, box, drawn, b)
                content = None  # painted around the object's box too
            elif isinstance(t, Lighting):
                t.paint(image, sil, content, drawn, b)
            elif isinstance(t, Backgrounds):
                t.paint(image, sil, box, drawn, b)
                content = None

    def _compose(self, b: int, image: np.ndarray, sil: np.ndarray, planes: np.ndarray, at,
                 drop: bool, laid: bool) -> None:
        """The leading Lighting / Backgrounds of pair b in one pass: the background's planes
        (or black) into ``image``, then the crop composited, lit and laid over them."""
        (y0, x0), (h, w), size = at, planes.shape[1:], image.shape[-1]
        if laid:
            self._backdrop.fill(list(image), self.drawn[self._lead - 1], b)
        else:
            image.fill(0)
        if self._light is not None:
            gains, rows, columns = self._light.slopes(self.drawn[0], b)
        else:
            gains, rows, columns = (1.0, 1.0, 1.0), 0.0, 0.0
        if len(planes) == 4 and not drop:
            alpha = planes[3]
        else:  # RGB, or RGBA whose alpha the background ignores
            if self._opaque is None or self._opaque.shape[0] < size:
                self._opaque = np.full((size, size), 255, np.uint8)
            alpha = self._opaque[:h, :w]
        compose_crop(planes, alpha, image, y0, x0, sil, np.array(gains, np.float32),
                     np.float32(rows), np.float32(columns), pixel_centres(size))

    def finish(self, small: dict) -> None:
        """Perturb ``small``'s cameras ``K``, ``R`` (B, 3, 3), ``t`` (B, 3) float32 (replaced);
        add ``occluded`` (B,) float32 when there are occluders."""
        for t, drawn in zip(self.transforms, self.drawn):
            if isinstance(t, CalibrationError):
                small.update(zip("KRt", t.perturb(*(small[k] for k in "KRt"), drawn)))
        if self.occluded is not None:
            small["occluded"] = self.occluded


def _inside(box, outer) -> bool:
    """Whether box (x, y, w, h) lies within ``outer`` (x, y, w, h); an empty box does."""
    x, y, w, h = box
    ox, oy, ow, oh = outer
    return not w or (ox <= x and oy <= y and x + w <= ox + ow and y + h <= oy + oh)
