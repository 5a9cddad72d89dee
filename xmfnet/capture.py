"""From a partial cloud or an RGB-D capture to the model's input and back (`xmfnet complete`).

A registered capture (depth and colour of the same camera, same size, intrinsics K) becomes a
partial cloud by back-projecting the depth pixels inside the object's mask; the image keeps the
colour inside the mask on black, as the training images are composited. The network works in
the image view's frame of the training data (:mod:`vipcdata.cameras`: the camera frame with y
and z flipped), normalised to the partial's centroid and largest radius, so the completion is
mapped back into the capture's camera frame and units (depth / ``depth_scale``). A partial cloud
of a generated object is in its canonical frame; :func:`view_rotation` turns it into a view's
(``cameras.json``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vipcdata.cameras import GL_TO_CV, backproject, reference_rotation
from vipcdata.drawing import to_rgb
from vipcdata.images import composite


class CaptureError(ValueError):
    """A capture file is missing, unreadable or inconsistent (the message names it); ``argument``
    names the input at fault where it is not the file the message names first ("view")."""

    def __init__(self, message: str, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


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


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (grey, RGB or RGBA, composited on black): what the
    loaders give the network.

    Raises:
        CaptureError: (``argument="image"``) for a file that is not a readable image.
    """
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{path}: not a readable image", "image")
    return to_rgb(img)


def view_rotation(cameras: str | Path, view: int) -> np.ndarray:
    """(3, 3) rotation from a generated object's canonical frame into view ``view``'s frame, from
    its ``cameras.json``.

    Raises:
        CaptureError: naming the file that is not a cameras.json, or (``argument="view"``) a view
            it does not have.
    """
    path = Path(cameras)
    try:
        views = json.loads(path.read_text())["views"]
        angles = [(float(v["azimuth"]), float(v["elevation"])) for v in views]
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise CaptureError(f"{path}: not a cameras.json ({type(e).__name__}: {e})") from None
    except (KeyError, TypeError) as e:
        raise CaptureError(f"{path}: not a cameras.json (no views with azimuth and elevation: "
                           f"{type(e).__name__} {e})") from None
    if not 0 <= view < len(angles):
        raise CaptureError(f"{path} has views 0..{len(angles) - 1}, not {view}", "view")
    return reference_rotation(*angles[view])


def read_input(partial=None, image=None, camera=None, view: int = 0, depth=None, rgb=None,
               intrinsics=None, mask=None, depth_scale: float | None = None
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One completion input: a partial cloud (``partial``, its view's ``image``, and for a
    generated object's canonical-frame partial its ``camera`` file and ``view``) or an RGB-D
    capture (``depth``, ``rgb``, ``intrinsics``, ``mask``, ``depth_scale``: :func:`read_capture`).

    Returns:
        (N, 3) float64 points, the (H, W, 3) uint8 RGB image (None without one) and the (3, 3)
        rotation into the view's frame for :func:`to_model_frame`.
    Raises:
        xmfnet.clouds.CloudError: for a partial that is not a cloud. CaptureError: for another
            file (``argument`` "image" or "view" where the message's first file is not at fault).
    """
    from .clouds import read_cloud

    if depth is not None:
        scale = {} if depth_scale is None else {"depth_scale": depth_scale}
        capture = read_capture(depth, rgb, intrinsics, mask, **scale)
        return capture.points, capture.image if rgb is not None else None, GL_TO_CV
    rotation = np.eye(3) if camera is None else view_rotation(camera, view)
    return read_cloud(partial), None if image is None else read_image(image), rotation


def to_model_frame(points: np.ndarray, rotation: np.ndarray = GL_TO_CV) -> tuple[np.ndarray, np.ndarray, float]:
    """(N, 3) points -> ((N, 3) float32 normalised view-frame partial, centre (3,), scale): the
    frame and normalisation :func:`xmfnet.inference.complete` expects. ``rotation`` (3, 3) takes
    the points into the view's frame: camera-frame points by default (GL_TO_CV, its own inverse;
    the camera offset cancels in the centring), :func:`view_rotation` for a generated object's."""
    view = np.asarray(points, np.float64) @ np.asarray(rotation, np.float64).T
    center = view.mean(axis=0)
    scale = float(np.linalg.norm(view - center, axis=1).max()) or 1.0
    return ((view - center) / scale).astype(np.float32), center, scale


def into_model_frame(points: np.ndarray, center: np.ndarray, scale: float,
                     rotation: np.ndarray = GL_TO_CV) -> np.ndarray:
    """(K, 3) points of the input's frame -> the model frame that :func:`to_model_frame` chose
    for the partial (its ``center`` and ``scale``), float32: a ground truth beside a completion."""
    view = np.asarray(points, np.float64) @ np.asarray(rotation, np.float64).T
    return ((view - center) / scale).astype(np.float32)


def from_model_frame(points: np.ndarray, center: np.ndarray, scale: float,
                     rotation: np.ndarray = GL_TO_CV) -> np.ndarray:
    """The inverse of :func:`to_model_frame`: (M, 3) model output -> the input's frame, float64."""
    return (np.asarray(points, np.float64) * scale + center) @ np.asarray(rotation, np.float64)
