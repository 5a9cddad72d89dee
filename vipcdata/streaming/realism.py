"""Image realism for training and evaluation: backgrounds, lighting, occluders, calibration error,
and the image-thresholded silhouette of the paper.

Each transform runs two ways, drawing the same random numbers in the same order (``draw``):

* as a batch transform ``t(batch, generator) -> batch`` (the :class:`vipcdata.loaders.StreamConfig`
  ``transforms`` contract, float32 batches): the reference, and what a stream runs for a
  realism transform placed after another kind (e.g. after :class:`vipcdata.augment.Mixup`);
* inside :func:`vipcdata.streaming.pairs.collate_pairs` through :class:`PairRealism`, on each
  pair's uint8 image as it is composited (lighting and background in the same compiled pass,
  the rest while the image is in cache), which is what a stream runs for the realism
  transforms at the head of its list: tens of microseconds per pair instead of float32 passes
  over the batch, and with realism alone the stream can send uint8 images. The two agree to within uint8 rounding
  (tests/vipcdata/test_realism.py; timings in docs/BENCHMARKS.md).

Seeded by the stream. They change what the network sees and leave the data's truth alone:
``silhouette`` stays the stored (rendered) one unless :class:`ThresholdSilhouette` replaces it,
and the cameras the rendering loss uses are perturbed only by :class:`CalibrationError`.

The foreground is the stored silhouette (exact ray casting): images arrive composited on black,
so ``min(image + background * (1 - silhouette), 1)`` puts a background behind the object (edge
pixels keep their rendered colour).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..images import blank_level, composite
from .occluder_kernel import occluder_shape
from .pair_kernels import brightest_at_least, compose_crop, packed_box

BACKGROUND_KINDS = ("solid", "texture", "images")
PATTERNS = 64  # procedural textures in the bank
WARP_BAND_BYTES = 56 * 1024  # OpenCV threads calls writing over 64 KB


def _uniform(lo_hi, shape, generator) -> torch.Tensor:
    lo, hi = lo_hi
    return lo + (hi - lo) * torch.rand(shape, generator=generator)


def _levels(colour: np.ndarray) -> np.ndarray:
    """(3,) float32 in [0, 1] -> (3,) uint8: the nearest levels (ties to even, as torch.round)."""
    return np.rint(colour * np.float32(255)).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def _coords(size: int) -> np.ndarray:
    """(size,) float32 pixel centres from -1 to 1 (torch.linspace's)."""
    return torch.linspace(-1, 1, size).numpy()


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
        # Batched draws: a few calls per batch, not four per sample (~19 against 1.6 us a pair)
        index = torch.randint(len(self._pool), (n,), generator=generator).tolist()
        share = _uniform((0.5, 1.0), (n,), generator).tolist()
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
        into the planes: ~0.7x ``cv2.resize`` of the three-channel crop, a flipped copy before
        it and the split after it (docs/BENCHMARKS.md); in bands of at most 56 KB, as a call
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
        noise plus a grating of random angle and frequency (~4 ms to synthesise one)."""
        if self._patterns is None or self._patterns.shape[-1] != size:
            g = torch.Generator().manual_seed(1234)
            coarse = torch.rand(PATTERNS, 1, 6, 6, generator=g)
            noise = F.interpolate(coarse, size=(size, size), mode="bicubic",
                                  align_corners=False).clamp(0, 1)
            angle = _uniform((0, math.pi), (PATTERNS, 1, 1, 1), g)
            freq = _uniform((4, 24), (PATTERNS, 1, 1, 1), g) * 2 * math.pi / size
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
            for plane, level in zip(planes, _levels(drawn["colour"][b]).tolist()):
                plane.fill(level)
        elif self.kind == "images":
            self._crop(drawn["crops"][b], size, planes)
        else:
            pattern = self._bank_levels(size)[int(drawn["flip"][b]), int(drawn["pattern"][b])]
            lo, hi = drawn["b"][b].tolist(), drawn["a"][b].tolist()
            for c, plane in enumerate(planes):  # 255 lo + (hi - lo) pattern, rounded: the
                # colours' blend in levels (never negative, so the absolute value changes
                # nothing; ~2/3 of addWeighted's time)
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


@dataclass
class Lighting:
    """Light that differs from the renderer's: an intensity gain, a colour gain per channel,
    and a linear ramp across the image along a random direction (light from one side),
    ``image * gain * colour * (1 + ramp)``, clipped to [0, 1]. It lights the image as it is
    when it runs: first in :func:`realism_transforms`, that is the object on black, its
    antialiased rim included (a rim pixel is the object's colour times its coverage, so it
    takes the same light).

    Attributes:
        gain: intensity range. colour: per-channel gain range. ramp: the ramp's amplitude
            (its value runs from -ramp to +ramp across the image).
    """

    gain: tuple[float, float] = (0.6, 1.4)
    colour: tuple[float, float] = (0.85, 1.15)
    ramp: float = 0.4

    def draw(self, n: int, generator: torch.Generator) -> dict:
        """The random numbers of n samples: ``gain`` (n,), ``colour`` (n, 3), ``angle`` (n,)."""
        return {"gain": _uniform(self.gain, (n,), generator),
                "colour": _uniform(self.colour, (n, 3), generator),
                "angle": _uniform((0, 2 * math.pi), (n,), generator)}

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img = batch["image"]
        n, _, size, _ = img.shape
        drawn = self.draw(n, generator)
        gain, colour = drawn["gain"].view(n, 1, 1, 1), drawn["colour"].view(n, 3, 1, 1)
        angle = drawn["angle"].view(n, 1, 1, 1)
        coords = torch.linspace(-1, 1, size)
        yy, xx = torch.meshgrid(coords, coords, indexing="ij")
        ramp = self.ramp * (xx * torch.cos(angle) + yy * torch.sin(angle)) / math.sqrt(2)
        field = (gain * colour * (1 + ramp)).to(img.device)
        return {**batch, "image": field.mul_(img).clamp_(0, 1)}

    def slopes(self, drawn: dict, b: int) -> tuple[list, float, float]:
        """Sample b's light as gains (3 floats) and the ramp's slopes along rows and columns:
        channel c's field at pixel (y, x) is ``gains[c] (1 + rows coords[y] + columns
        coords[x])``, coords the pixel centres from -1 to 1 (``drawn``: :meth:`draw`'s, as
        numpy)."""
        slope, angle = self.ramp / math.sqrt(2), float(drawn["angle"][b])
        gains = (drawn["gain"][b] * drawn["colour"][b]).tolist()  # float32 products
        return gains, slope * math.sin(angle), slope * math.cos(angle)

    def paint(self, image: np.ndarray, sil: np.ndarray, box, drawn: dict, b: int) -> None:
        """Sample b's light on ``image`` (3, S, S) uint8 in place; ``box`` (x, y, w, h): where
        the image is not 0 (None: anywhere), the only part computed (``sil`` unused;
        ``drawn``: :meth:`draw`'s, as numpy). :class:`PairRealism` lights the usual case (the
        object on black, first) in its compiled composition instead."""
        size = image.shape[-1]
        x0, y0, w, h = box if box is not None else (0, 0, size, size)
        if not w or not h:
            return
        gains, rows, columns = self.slopes(drawn, b)
        coords = _coords(size)
        # 1 + ramp, a plane (float32: Python floats are weak)
        field = (1 + rows * coords[y0:y0 + h])[:, None] + columns * coords[x0:x0 + w]
        for c, gain in enumerate(gains):
            plane = image[c, y0:y0 + h, x0:x0 + w]
            cv2.multiply(plane, field, dst=plane, scale=gain, dtype=cv2.CV_8U)  # rounds, saturates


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
        # cv2: ~3x np.count_nonzero on uint8 masks
        area = torch.tensor([cv2.countNonZero(sil) for sil in silhouettes], dtype=torch.int64)
        on = (torch.rand(n, generator=generator) < self.p) & (area > 0)
        fraction = _uniform(self.fraction, (n,), generator)
        centre = (torch.rand(n, generator=generator) * area).long()
        return {"on": on, "fraction": fraction,
                "centre": torch.minimum(centre, area - 1).clamp_(min=0),  # u area may round up
                "aspect": _uniform((0.5, 2.0), (n,), generator),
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
        # cost ~20 us a pair more (docs/BENCHMARKS.md)
        return self._shape(sil, box, drawn, b, image, _levels(drawn["colour"][b]))[3]


@dataclass
class CalibrationError:
    """Camera errors for the rendering loss: relative focal error, principal point shift,
    rotation about a random axis, translation; each N(0, sigma) per sample. The network's
    inputs are unchanged; the cameras ``K, R, t`` the loss renders with are not the true ones.

    Attributes:
        focal_sigma: relative (0.02: 2% focal length error).
        principal_sigma_px: pixels. rotation_sigma_deg: degrees. translation_sigma: object
            units (radius 1).
    """

    focal_sigma: float = 0.02
    principal_sigma_px: float = 2.0
    rotation_sigma_deg: float = 1.0
    translation_sigma: float = 0.02

    def draw(self, n: int, generator: torch.Generator) -> dict:
        """Standard normal draws of n samples: ``focal`` (n,), ``principal`` (n, 2), ``axis``
        (n, 3), ``angle`` (n,), ``shift`` (n, 3)."""
        names = (("focal", (n,)), ("principal", (n, 2)), ("axis", (n, 3)), ("angle", (n,)),
                 ("shift", (n, 3)))
        return {k: torch.randn(shape, generator=generator) for k, shape in names}

    def perturb(self, K: np.ndarray, R: np.ndarray, t: np.ndarray, drawn: dict):
        """(B, 3, 3), (B, 3, 3), (B, 3) float32 cameras -> new ones with :meth:`draw`'s errors
        (``drawn`` as numpy). Numpy: on 3 x 3 matrices torch's per-call overhead made this
        0.41 ms per batch of 32, numpy's 0.18 (docs/BENCHMARKS.md)."""
        K = K.copy()
        f = 1 + np.float32(self.focal_sigma) * drawn["focal"]
        K[:, 0, 0] *= f
        K[:, 1, 1] *= f
        K[:, :2, 2] += np.float32(self.principal_sigma_px) * drawn["principal"]
        axis = drawn["axis"] / np.linalg.norm(drawn["axis"], axis=1, keepdims=True)
        dR = _axis_angle(axis, drawn["angle"] * np.float32(math.radians(self.rotation_sigma_deg)))
        return K, dR.astype(R.dtype) @ R, t + np.float32(self.translation_sigma) * drawn["shift"]

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        drawn = {k: v.numpy() for k, v in self.draw(len(batch["K"]), generator).items()}
        cams = self.perturb(*(batch[k].cpu().numpy() for k in "KRt"), drawn)
        return {**batch, **{k: torch.from_numpy(c).to(batch[k].device) for k, c in zip("KRt", cams)}}


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(n, 3) unit axes, (n,) angles -> (n, 3, 3) rotations (Rodrigues)."""
    x, y, z = axis.T
    zero = np.zeros_like(x)
    cross = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).reshape(-1, 3, 3)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3, dtype=axis.dtype) + s * cross + (1 - c) * cross @ cross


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


PAIR_TRANSFORMS = (Lighting, Backgrounds, Occluders, CalibrationError, ThresholdSilhouette)


class PairRealism:
    """Realism transforms inside :func:`vipcdata.streaming.pairs.collate_pairs`: each pair's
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
        # (~1.6 us from packed rows, ~7 us by cv2.boundingRect).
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
                     np.float32(rows), np.float32(columns), _coords(size))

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
