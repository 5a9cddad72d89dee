"""Image helpers every stage shares: resizing, compositing on a background, depth PNG codes.

One implementation of each, so a generated render, a shard decoded by the loader and a preview
agree on every pixel.
"""

from __future__ import annotations

import cv2
import numpy as np

DEPTH_LEVELS = 65534  # uint16 codes 1..65535; 0 marks background


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """Resize a square uint8 (S, S[, C]) image to (size, size); colour on premultiplied alpha
    (channel order free, alpha last), so the colour of transparent pixels cannot bleed into
    edges (and is 0 afterwards).

    Colour images are enlarged with Pillow's bilinear filter, which is what the reference
    loader's ``transforms.Resize(224)`` applies to the release's 137 px PIL images: the same
    pixels, so ``PairConfig.reference()`` sees what it sees (Pillow premultiplies RGBA too).
    Reductions and masks (2-D) use cv2 (area / bilinear), faster than Pillow.
    """
    if img.shape[0] == size:
        return img
    colour = img.ndim == 3 and img.shape[2] in (3, 4)
    if colour and size > img.shape[0]:
        from PIL import Image

        out = Image.fromarray(np.ascontiguousarray(img)).resize((size, size), Image.BILINEAR)
        return np.array(out, dtype=np.uint8)  # RGBA / RGB inferred from the channel count
    interp = cv2.INTER_LINEAR if size > img.shape[0] else cv2.INTER_AREA
    if colour and img.shape[2] == 4:
        premult = cv2.cvtColor(img, cv2.COLOR_RGBA2mRGBA)
        return cv2.cvtColor(cv2.resize(premult, (size, size), interpolation=interp),
                            cv2.COLOR_mRGBA2RGBA)
    return cv2.resize(img, (size, size), interpolation=interp)


BACKGROUNDS = {"black": 0, "white": 255}


def blank_level(channels: int, background) -> int:
    """The level :func:`composite` gives a pixel whose ``channels`` (3 or 4) planes are all 0:
    the background's grey for RGBA (alpha 0), 0 for RGB or ``drop``."""
    return 0 if channels == 3 or background == "drop" else BACKGROUNDS.get(background, background)


def composite(planes: np.ndarray, background, out: np.ndarray | None = None,
              at: tuple[int, int] | None = None) -> np.ndarray:
    """RGB(A) planes on a background: ``(c a + g (255 - a)) / 255`` rounded to the nearest
    integer (never a tie: 255 is odd), for background grey level g.

    Args:
        planes: (3|4, h, w) uint8 RGB(A), straight alpha (3 planes: used as they are).
        background: ``black``, ``white``, a grey level 0..255, or ``drop`` (the stored colour,
            alpha ignored: the reference loader's way).
        out: (3, S, S) uint8 to write into (e.g. a batch's image), else a new (3, h, w) array.
        at: (y0, x0) where ``planes``, a crop of the image outside which every value is 0, sit
            in ``out``; the rest of ``out`` gets what those zeros would have given.
    Returns:
        (3, S, S) uint8 RGB, ``out`` when given.
    """
    if at is not None:
        (y0, x0), (h, w) = at, planes.shape[1:]
        if (h, w) != out.shape[1:]:
            out[...] = blank_level(planes.shape[0], background)
        composite(planes, background, out[:, y0:y0 + h, x0:x0 + w])
        return out
    if out is None:
        out = np.empty((3,) + planes.shape[1:], np.uint8)
    if planes.shape[0] == 3 or background == "drop":
        np.copyto(out, planes[:3])
        return out
    grey = BACKGROUNDS.get(background, background)
    if not isinstance(grey, (int, np.integer)) or not 0 <= grey <= 255:
        raise ValueError(f"background must be black, white, drop or 0..255, got {background!r}")
    alpha = planes[3]
    if grey in (0, 255):  # cv2's SIMD path; rounds c a / 255 exactly as the formula does
        for c in range(3):
            cv2.multiply(planes[c], alpha, dst=out[c], scale=1.0 / 255.0)
        if grey == 255:  # round(c a / 255) + 255 - a == round(the formula); c a / 255 <= a
            inverse = cv2.bitwise_not(alpha)
            for c in range(3):
                cv2.add(out[c], inverse, dst=out[c])
        return out
    a = alpha.astype(np.uint32)
    for c in range(3):
        out[c] = (planes[c] * a + grey * (255 - a) + 127) // 255
    return out


def encode_depth(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) float camera z (0 = background) -> (H, W) uint16 codes; see :func:`decode_depth`."""
    code = np.zeros(depth.shape, np.uint16)
    hit = depth > 0
    q = np.round((depth[hit] - near) / (far - near) * DEPTH_LEVELS)
    code[hit] = 1 + np.clip(q, 0, DEPTH_LEVELS).astype(np.uint16)
    return code


def decode_depth(code: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W) uint16 codes -> (H, W) float32 camera z, 0 for background (step (far-near)/65534)."""
    z = near + (code.astype(np.float64) - 1) / DEPTH_LEVELS * (far - near)
    return np.where(code > 0, z, 0.0).astype(np.float32)
