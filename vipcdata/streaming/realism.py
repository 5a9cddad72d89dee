"""Image realism for training and evaluation: backgrounds, lighting, occluders, calibration error,
and the image-thresholded silhouette of the paper.

Batch transforms ``t(batch, generator) -> batch`` (the :class:`vipcdata.loaders.StreamConfig`
``transforms`` contract, float32 batches), seeded by the stream. They change what the network
sees and leave the data's truth alone: ``silhouette`` stays the stored (rendered) one unless
:class:`ThresholdSilhouette` replaces it, and the cameras the rendering loss uses are perturbed
only by :class:`CalibrationError`.

The foreground is the stored silhouette (exact ray casting): images arrive composited on black,
so ``image + background * (1 - silhouette)`` puts a background behind the object (edge pixels
keep their rendered colour).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

BACKGROUND_KINDS = ("solid", "texture", "images")


def _uniform(lo_hi, shape, generator) -> torch.Tensor:
    lo, hi = lo_hi
    return lo + (hi - lo) * torch.rand(shape, generator=generator)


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
        self._pool, self._patterns = None, None
        if self.kind == "images":
            self._pool = _read_folder(self.folder)

    def make(self, n: int, size: int, generator: torch.Generator) -> torch.Tensor:
        """(n, 3, size, size) float backgrounds in [0, 1]."""
        if self.kind == "solid":
            return torch.rand(n, 3, 1, 1, generator=generator).expand(n, 3, size, size)
        if self.kind == "texture":
            bank = self._bank(size)
            pattern = bank[torch.randint(len(bank), (n,), generator=generator)]
            flip = torch.rand(n, generator=generator) < 0.5
            pattern = torch.where(flip.view(n, 1, 1, 1), pattern.transpose(-1, -2), pattern)
            a, b = torch.rand(2, n, 3, 1, 1, generator=generator)
            return b + (a - b) * pattern  # two random colours
        pool = self._pool
        pick = torch.randint(len(pool), (n,), generator=generator)
        out = torch.empty(n, 3, size, size)
        for k, i in enumerate(pick.tolist()):
            img = pool[i]
            side = min(img.shape[1:])
            crop = int(_uniform((0.5, 1.0), (), generator) * side)
            y = int(torch.randint(img.shape[1] - crop + 1, (), generator=generator))
            x = int(torch.randint(img.shape[2] - crop + 1, (), generator=generator))
            patch = img[None, :, y:y + crop, x:x + crop]
            if torch.rand((), generator=generator) < 0.5:
                patch = patch.flip(-1)
            out[k] = F.interpolate(patch, size=(size, size), mode="area")[0]
        return out

    def _bank(self, size: int, count: int = 64) -> torch.Tensor:
        """(count, 1, size, size) grey patterns, made once per size from a fixed seed: smooth
        noise plus a grating of random angle and frequency (~0.1 ms per sample to colour and
        blend, against ~4 ms to synthesise one)."""
        if self._patterns is None or self._patterns.shape[-1] != size:
            g = torch.Generator().manual_seed(1234)
            coarse = torch.rand(count, 1, 6, 6, generator=g)
            noise = F.interpolate(coarse, size=(size, size), mode="bicubic",
                                  align_corners=False).clamp(0, 1)
            angle = _uniform((0, math.pi), (count, 1, 1, 1), g)
            freq = _uniform((4, 24), (count, 1, 1, 1), g) * 2 * math.pi / size
            yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
            phase = (xx * torch.cos(angle) + yy * torch.sin(angle)) * freq
            self._patterns = (0.6 * noise + 0.4 * (0.5 + 0.5 * torch.sin(phase))).clamp(0, 1)
        return self._patterns

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img, sil = batch["image"], batch["silhouette"]
        n, _, size, _ = img.shape
        on = torch.rand(n, generator=generator) < self.p
        bg = self.make(n, size, generator).to(img.device, img.dtype)
        out = torch.addcmul(img, bg, 1 - sil)
        return {**batch, "image": torch.where(on.view(n, 1, 1, 1).to(img.device), out, img)}


def _read_folder(folder) -> list[torch.Tensor]:
    import cv2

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
        img = cv2.resize(img, None, fx=side, fy=side, interpolation=cv2.INTER_AREA)
        pool.append(torch.from_numpy(img[..., ::-1].copy()).permute(2, 0, 1).float() / 255)
    if not pool:
        raise ValueError(f"background images: no PNG or JPEG in {folder}")
    return pool


@dataclass
class Lighting:
    """Light that differs from the renderer's: on the object only, an intensity gain, a colour
    gain per channel, and a linear ramp across the image along a random direction (light from
    one side), ``image * gain * colour * (1 + ramp)``, clipped to [0, 1].

    Attributes:
        gain: intensity range. colour: per-channel gain range. ramp: the ramp's amplitude
            (its value runs from -ramp to +ramp across the image).
    """

    gain: tuple[float, float] = (0.6, 1.4)
    colour: tuple[float, float] = (0.85, 1.15)
    ramp: float = 0.4

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img, sil = batch["image"], batch["silhouette"]
        n, _, size, _ = img.shape
        gain = _uniform(self.gain, (n, 1, 1, 1), generator)
        colour = _uniform(self.colour, (n, 3, 1, 1), generator)
        angle = _uniform((0, 2 * math.pi), (n, 1, 1, 1), generator)
        coords = torch.linspace(-1, 1, size)
        yy, xx = torch.meshgrid(coords, coords, indexing="ij")
        ramp = self.ramp * (xx * torch.cos(angle) + yy * torch.sin(angle)) / math.sqrt(2)
        # image x (1 + sil (factor - 1)): the factor on the object, 1 around it
        field = (gain * colour * (1 + ramp)).to(img.device).sub_(1).mul_(sil).add_(1)
        return {**batch, "image": field.mul_(img).clamp_(0, 1)}


@dataclass
class Occluders:
    """A random ellipse or rectangle in front of the object, centred on one of its pixels,
    covering a drawn fraction of its silhouette (the size is that quantile of the pixels'
    distances in the shape's metric, so the fraction is met to one pixel), in a random colour. The stored
    silhouette is unchanged; ``occluded`` (B,) gives the fraction covered.

    Attributes:
        fraction: range of the covered share of the silhouette.
        p: probability per sample.
    """

    fraction: tuple[float, float] = (0.1, 0.3)
    p: float = 1.0

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        img, sil = batch["image"].clone(), batch["silhouette"]
        n, _, size, _ = img.shape
        covered = torch.zeros(n)
        yy, xx = torch.meshgrid(torch.arange(size, dtype=torch.float32),
                                torch.arange(size, dtype=torch.float32), indexing="ij")
        for b in range(n):
            inside = sil[b, 0] > 0.5
            area = int(inside.sum())
            if area == 0 or torch.rand((), generator=generator) >= self.p:
                continue
            want = float(_uniform(self.fraction, (), generator))
            ys, xs = torch.nonzero(inside, as_tuple=True)
            k = int(torch.randint(len(ys), (), generator=generator))
            cy, cx = float(ys[k]), float(xs[k])
            aspect = float(_uniform((0.5, 2.0), (), generator))
            rect = bool(torch.rand((), generator=generator) < 0.5)

            def reach(y, x):  # the shape's size at which it reaches (y, x)
                dy, dx = (y - cy) / aspect, (x - cx) * aspect
                return dy.abs().maximum(dx.abs()) if rect else torch.sqrt(dy * dy + dx * dx)

            # Coverage at size r = share of silhouette pixels with reach <= r: a quantile.
            need = max(1, math.ceil(want * area))
            r = float(torch.kthvalue(reach(ys.float(), xs.float()), need).values)
            mask = reach(yy, xx) <= r
            colour = torch.rand(3, generator=generator).to(img.dtype)
            img[b] = torch.where(mask, colour.view(3, 1, 1), img[b])
            covered[b] = float((mask & inside).sum()) / area
        return {**batch, "image": img, "occluded": covered}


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

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        K, R, t = batch["K"].clone(), batch["R"], batch["t"]
        n = K.shape[0]
        f = 1 + self.focal_sigma * torch.randn(n, generator=generator)
        K[:, 0, 0] *= f
        K[:, 1, 1] *= f
        K[:, :2, 2] += self.principal_sigma_px * torch.randn(n, 2, generator=generator)
        axis = torch.randn(n, 3, generator=generator)
        axis = axis / axis.norm(dim=1, keepdim=True)
        angle = torch.randn(n, generator=generator) * math.radians(self.rotation_sigma_deg)
        dR = _axis_angle(axis, angle).to(R.dtype)
        t_new = t + self.translation_sigma * torch.randn(n, 3, generator=generator).to(t.dtype)
        return {**batch, "K": K, "R": dR @ R, "t": t_new}


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(n, 3) unit axes, (n,) angles -> (n, 3, 3) rotations (Rodrigues)."""
    x, y, z = axis.unbind(1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).view(-1, 3, 3)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return torch.eye(3) + s * cross + (1 - c) * cross @ cross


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
