"""Backgrounds behind the object: a solid colour, procedural textures, or crops of images."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from .common import to_levels, uniform

BACKGROUND_KINDS = ("solid", "texture", "images")
PATTERNS = 64  # procedural textures in the bank
WARP_BAND_BYTES = 56 * 1024  # OpenCV threads calls writing over 64 KB


@dataclass
class Backgrounds:
    """Something behind the object.

    Attributes:
        kind: ``solid`` (one random colour), ``texture`` (procedural: smooth noise plus a
            random grating, in two random colours) or ``images`` (random crops of the images
            in ``folder``, flipped at random).
        folder: images for ``images`` (PNG/JPEG, any size; read once, resized).
        p: probability per sample.
    """

    kind: str = "texture"
    folder: str | None = None
    p: float = 1.0

    def __post_init__(self):
        if self.kind not in BACKGROUND_KINDS:
            raise ValueError(f"background kind must be one of {BACKGROUND_KINDS}")
        self._pool, self._patterns, self._levels, self._planes = None, None, None, None
        if self.kind == "images":
            self._pool = _read_folder(self.folder)

    def draw(self, n: int, generator: torch.Generator) -> dict:
        """The random numbers of n samples: ``on`` (n,) bool and, by kind, ``colour`` (n, 3)
        (solid); ``pattern`` (n,) bank indices, ``flip`` (n,) bool (transposed), ``a``, ``b``
        (n, 3) colours (texture); ``crops`` [(pool index, y, x, side, flip)] (images)."""
        on = torch.rand(n, generator=generator) < self.p
        if self.kind == "solid":
            return {"on": on, "colour": torch.rand(n, 3, generator=generator)}
        if self.kind == "texture":
            pattern = torch.randint(PATTERNS, (n,), generator=generator)
            flip = torch.rand(n, generator=generator) < 0.5
            a, b = torch.rand(2, n, 3, generator=generator)
            return {"on": on, "pattern": pattern, "flip": flip, "a": a, "b": b}
        # Batched draws: a few calls per batch, not four per sample (each call has its overhead)
        index = torch.randint(len(self._pool), (n,), generator=generator).tolist()
        share = uniform((0.5, 1.0), (n,), generator).tolist()
        where = torch.rand(n, 2, generator=generator).tolist()
        flip = (torch.rand(n, generator=generator) < 0.5).tolist()
        crops = []
        for i, f, (v, u), fl in zip(index, share, where, flip):
            height, width = self._pool[i].shape[1:]
            side = int(f * min(height, width))
            y = min(int(v * (height - side + 1)), height - side)
            x = min(int(u * (width - side + 1)), width - side)
            crops.append((i, y, x, side, fl))
        return {"on": on, "crops": crops}

    def make(self, drawn: dict, size: int) -> torch.Tensor:
        """(n, 3, size, size) float backgrounds in [0, 1] of :meth:`draw`'s numbers."""
        n = len(drawn["on"])
        if self.kind == "solid":
            return drawn["colour"].view(n, 3, 1, 1).expand(n, 3, size, size)
        if self.kind == "texture":
            pattern = self._bank(size)[drawn["pattern"]]
            pattern = torch.where(drawn["flip"].view(n, 1, 1, 1), pattern.transpose(-1, -2),
                                  pattern)
            a, b = drawn["a"].view(n, 3, 1, 1), drawn["b"].view(n, 3, 1, 1)
            return b + (a - b) * pattern  # two random colours
        crops = np.empty((n, 3, size, size), np.uint8)
        for k, crop in enumerate(drawn["crops"]):
            self._crop(crop, size, crops[k])
        return torch.from_numpy(crops).float() / 255

    def _crop(self, crop: tuple, size: int, out) -> None:
        """One drawn crop of a pool image resized into ``out``, 3 planes (size, size) uint8
        RGB: bilinearly (pixel centres aligned, as ``cv2.resize``; the crop's edge pixels
        replicated) unless it shrinks by more than 1.5x (then cv2's area filter, against
        aliasing; for 224 px images it never does, the pool's short side being 256 px).

        The bilinear resize is ``cv2.warpAffine`` of each plane, the flip in its map, straight
        into the planes: cheaper than ``cv2.resize`` of the three-channel crop, a flipped copy
        before it and the split after it (docs/BENCHMARKS.md); in bands of at most 56 KB, as a call
        writing over 64 KB goes to OpenCV's thread pool and would start it (a test checks)."""
        i, y, x, side, flip = crop
        planes = self._pool[i][:, y:y + side, x:x + side]
        if side > 1.5 * size:
            for plane, dst in zip(planes, out):
                cv2.resize(cv2.flip(plane, 1) if flip else plane, (size, size), dst=dst,
                           interpolation=cv2.INTER_AREA)
            return
        s = side / size  # out pixel (u, v) samples the crop at ((u + .5) s - .5, (v + .5) s - .5)
        M = np.array([[-s if flip else s, 0.0, side - 0.5 - 0.5 * s if flip else 0.5 * s - 0.5],
                      [0.0, s, 0.0]])
        rows = math.ceil(size / math.ceil(size * size / WARP_BAND_BYTES))
        for r in range(0, size, rows):
            M[1, 2] = (r + 0.5) * s - 0.5
            for plane, dst in zip(planes, out):
                band = dst[r:r + rows]
                cv2.warpAffine(plane, M, (size, len(band)), dst=band,
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)

    def _bank(self, size: int) -> torch.Tensor:
        """(PATTERNS, 1, size, size) grey patterns, made once per size from a fixed seed: smooth
        noise plus a grating of random angle and frequency (kept: costly to synthesise)."""
        if self._patterns is None or self._patterns.shape[-1] != size:
            g = torch.Generator().manual_seed(1234)
            coarse = torch.rand(PATTERNS, 1, 6, 6, generator=g)
            noise = F.interpolate(coarse, size=(size, size), mode="bicubic",
                                  align_corners=False).clamp(0, 1)
            angle = uniform((0, math.pi), (PATTERNS, 1, 1, 1), g)
            freq = uniform((4, 24), (PATTERNS, 1, 1, 1), g) * 2 * math.pi / size
            yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
            phase = (xx * torch.cos(angle) + yy * torch.sin(angle)) * freq
            self._patterns = (0.6 * noise + 0.4 * (0.5 + 0.5 * torch.sin(phase))).clamp(0, 1)
        return self._patterns

    def _bank_levels(self, size: int) -> np.ndarray:
        """(2, PATTERNS, size, size) uint8: the bank as levels 0..255, then transposed (6.4 MB
        at 224 px, once per worker: a pair's texture is then one arithmetic pass per channel)."""
        if self._levels is None or self._levels.shape[-1] != size:
            levels = (self._bank(size)[:, 0] * 255).round().to(torch.uint8)
            self._levels = torch.stack([levels, levels.transpose(-1, -2)]).contiguous().numpy()
        return self._levels

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img, sil = batch["image"], batch["silhouette"]
        n, _, size, _ = img.shape
        drawn = self.draw(n, generator)
        bg = self.make(drawn, size).to(img.device, img.dtype)
        # Clipped: an edge pixel outside the silhouette already has some of the object's colour.
        out = torch.addcmul(img, bg, 1 - sil).clamp_(max=1)
        on = drawn["on"].view(n, 1, 1, 1).to(img.device)
        return {**batch, "image": torch.where(on, out, img)}

    def fill(self, planes, drawn: dict, b: int) -> None:
        """Write sample b's background into ``planes``, 3 of (S, S) uint8 (``drawn``:
        :meth:`draw`'s, as numpy)."""
        size = planes[0].shape[-1]
        if self.kind == "solid":
            for plane, level in zip(planes, to_levels(drawn["colour"][b]).tolist()):
                plane.fill(level)
        elif self.kind == "images":
            self._crop(drawn["crops"][b], size, planes)
        else:
            pattern = self._bank_levels(size)[int(drawn["flip"][b]), int(drawn["pattern"][b])]
            lo, hi = drawn["b"][b].tolist(), drawn["a"][b].tolist()
            for c, plane in enumerate(planes):  # 255 lo + (hi - lo) pattern, rounded: the
                # colours' blend in levels (never negative, so the absolute value changes
                # nothing; cheaper than addWeighted)
                cv2.convertScaleAbs(pattern, plane, hi[c] - lo[c], 255.0 * lo[c])

    def paint(self, image: np.ndarray, sil: np.ndarray, box, drawn: dict, b: int) -> None:
        """Sample b's background behind ``image`` (3, S, S) uint8 in place: ``min(image +
        background, 255)`` outside ``sil`` (S, S) uint8 {0, 1} (``box`` unused; ``drawn``:
        :meth:`draw`'s, as numpy). :class:`PairRealism` lays the usual case (the object on
        black, lit or not) over :meth:`fill`'s planes in one compiled pass instead."""
        if not drawn["on"][b]:
            return
        size = image.shape[-1]
        if self._planes is None or self._planes[0].shape != (size, size):
            self._planes = [np.empty((size, size), np.uint8) for _ in range(3)]
        self.fill(self._planes, drawn, b)
        # Masked adds of planes, never of a scalar: cv2's masked add of a scalar starts its
        # thread pool, which hangs every later fork of the process (DataLoader workers).
        outside = 1 - sil
        for c, plane in enumerate(self._planes):
            cv2.add(image[c], plane, dst=image[c], mask=outside)


def _read_folder(folder) -> list[np.ndarray]:
    """The folder's images as (3, H, W) uint8 RGB planes, their short side 256 px."""
    from PIL import Image

    if folder is None or not Path(folder).is_dir():
        raise ValueError(f"background images: {folder} is not a folder")
    pool = []
    for path in sorted(Path(folder).iterdir()):
        if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
            continue
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{path}: not a readable image")
        side = 256 / min(img.shape[:2])  # keep them small: crops are resized anyway
        # Pillow's box filter, not cv2.resize: on large images that starts cv2's thread pool in
        # this (often the main) process, and DataLoader workers forked after it hang.
        small = Image.fromarray(np.ascontiguousarray(img[..., ::-1])).resize(
            (round(img.shape[1] * side), round(img.shape[0] * side)), Image.BOX)
        pool.append(np.ascontiguousarray(np.array(small).transpose(2, 0, 1)))
    if not pool:
        raise ValueError(f"background images: no PNG or JPEG in {folder}")
    return pool
