"""From an RGB-D capture to the model's input and back (`xmfnet complete --depth ...`).

A registered capture (depth and colour of the same camera, same size, intrinsics K) becomes a
partial cloud by back-projecting the depth pixels inside the object's mask; the image keeps the
colour inside the mask on black, as the training images are composited. The network works in
the image view's frame of the training data (:mod:`vipcdata.cameras`: the camera frame with y
and z flipped), normalised to the partial's centroid and largest radius, so the completion is
mapped back into the capture's camera frame and units (depth / ``depth_scale``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vipcdata.cameras import GL_TO_CV, backproject
from vipcdata.images import composite


class CaptureError(ValueError):
    """A capture file is missing, unreadable or inconsistent (the message names it)."""


@dataclass
class Capture:
    """A capture read by :func:`read_capture`.

    Attributes:
        points: (N, 3) float64 camera-frame points (OpenCV axes), in depth units / scale.
        image: (H, W, 3) uint8 RGB, black outside the mask.
        K: (3, 3) float64 intrinsics.
        mask: (H, W) bool, the pixels the partial came from.
    """

    points: np.ndarray
    image: np.ndarray
    K: np.ndarray
    mask: np.ndarray


def read_intrinsics(path) -> np.ndarray:
    """(3, 3) K from JSON: ``{"K": [[fx, s, cx], [0, fy, cy], [0, 0, 1]]}`` or
    ``{"fx": .., "fy": .., "cx": .., "cy": ..}`` (``skew`` optional)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        if "K" in doc:
            K = np.asarray(doc["K"], dtype=np.float64)
        else:
            K = np.array([[doc["fx"], doc.get("skew", 0.0), doc["cx"]],
                          [0.0, doc["fy"], doc["cy"]], [0.0, 0.0, 1.0]], dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CaptureError(f"{path}: not an intrinsics file ({type(e).__name__}: {e}); expected "
                           f'{{"K": 3x3}} or {{"fx", "fy", "cx", "cy"}}') from None
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CaptureError(f"{path}: K must be a finite 3x3 with positive focal lengths")
    return K


def _read_image(path, what: str, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            return np.load(path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise CaptureError(f"{path}: unreadable {what} ({e})") from None
    img = cv2.imread(str(path), flags)
    if img is None:
        raise CaptureError(f"{path}: missing or not a readable {what} image")
    return img


def read_capture(depth, rgb, intrinsics, mask=None, depth_scale: float = 1000.0) -> Capture:
    """Read a registered RGB-D capture.

    Args:
        depth: depth image: 16-bit PNG (``depth_scale`` units per output unit, e.g. 1000 for
            millimetres -> metres) or ``.npy`` float; 0 (or non-finite) = no measurement.
        rgb: colour image of the same size (PNG/JPEG, BGR(A) as cv2 reads it), or None.
        intrinsics: JSON file for :func:`read_intrinsics`.
        mask: optional image of the same size, > 127 on the object (default: every measured
            depth pixel).
    """
    if not depth_scale > 0:
        raise CaptureError(f"--depth-scale must be > 0, got {depth_scale}")
    K = read_intrinsics(intrinsics)
    raw = _read_image(depth, "depth")
    if raw.ndim != 2:
        raise CaptureError(f"{depth}: a depth image has one channel, this one {raw.shape}")
    z = raw.astype(np.float64) / depth_scale
    keep = np.isfinite(z) & (z > 0)
    if mask is not None:
        m = _read_image(mask, "mask", cv2.IMREAD_GRAYSCALE)
        if m.shape != z.shape:
            raise CaptureError(f"{mask}: mask is {m.shape[::-1]} pixels, depth {z.shape[::-1]}")
        keep &= m > 127
    points = backproject(z, K, keep)
    if len(points) < 16:
        raise CaptureError(f"{depth}: only {len(points)} measured pixels inside the mask")
    image = np.zeros(z.shape + (3,), np.uint8)
    if rgb is not None:
        colour = _read_image(rgb, "colour")
        if colour.shape[:2] != z.shape:
            raise CaptureError(f"{rgb}: colour is {colour.shape[1::-1]} pixels, depth "
                               f"{z.shape[::-1]}: the capture must be registered")
        if colour.ndim == 2:
            colour = cv2.cvtColor(colour, cv2.COLOR_GRAY2BGR)
        if colour.dtype != np.uint8:
            colour = (colour / np.iinfo(colour.dtype).max * 255).round().astype(np.uint8)
        planes = np.concatenate([np.moveaxis(colour[..., 2::-1], -1, 0),
                                 np.where(keep, 255, 0).astype(np.uint8)[None]])
        image = np.ascontiguousarray(np.moveaxis(composite(planes, "black"), 0, -1))
    return Capture(points, image, K, keep)


def to_model_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(N, 3) camera-frame points -> ((N, 3) float32 normalised view-frame partial, centre (3,),
    scale): the frame and normalisation :func:`xmfnet.inference.complete` expects."""
    view = points @ GL_TO_CV  # GL_TO_CV is its own inverse; the camera offset cancels below
    center = view.mean(axis=0)
    scale = float(np.linalg.norm(view - center, axis=1).max()) or 1.0
    return ((view - center) / scale).astype(np.float32), center, scale


def from_model_frame(points: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    """The inverse of :func:`to_model_frame`: (M, 3) model output -> camera frame float64."""
    return (np.asarray(points, np.float64) * scale + center) @ GL_TO_CV
