"""Cameras: 3D-R2N2-style sampling, K and R|t, metadata lines, the reference view frame.

Conventions (also in docs/FORMAT.md):

* World = the object's normalised canonical frame (ShapeNet axes, +y up, unit sphere).
* Camera extrinsics R, t map world to camera, ``x_cam = R @ x_world + t``, OpenCV axes
  (x right, y down, z forward). Intrinsics K use the OpenCV pixel convention: the centre of
  pixel (column i, row j) is at (u, v) = (i, j).
* The *view frame* of view v is the frame the ShapeNet-ViPC ``.dat`` files use:
  ``p_v = Rx(el) @ Ry(pi - az) @ p`` (see :func:`reference_rotation`). We place our cameras so
  that this frame is the camera's OpenGL frame moved to the object centre: x right, y up, and
  the camera on the +z axis at distance d, looking at the origin. Hence, in the view frame,
  R_view = diag(1, -1, -1) and t_view = (0, 0, d) for every view.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

# Blender's default lens (35 mm on a 32 mm sensor), the camera 3D-R2N2 actually rendered with.
BLENDER_DEFAULT_FOV_DEG = 2.0 * math.degrees(math.atan(16.0 / 35.0))
# OpenGL camera axes (x right, y up, looking down -z) -> OpenCV axes (x right, y down, z forward).
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class CameraSampling:
    """Ranges for drawing views the 3D-R2N2 way; each pair is [low, high).

    Attributes:
        azimuth_deg: azimuth range in degrees.
        elevation_deg: elevation range in degrees.
        inplane_deg: in-plane rotation range in degrees (3D-R2N2 uses 0; we require 0).
        distance_ratio: ratio range; distance = ratio * max_distance.
        fov_deg: horizontal field of view of the pinhole camera, degrees.
        margin: the unit sphere must fit in the image with this factor to spare at the closest
            allowed distance; it sets ``max_distance`` (see :meth:`max_distance`).
    """

    azimuth_deg: tuple[float, float] = (0.0, 360.0)
    elevation_deg: tuple[float, float] = (25.0, 30.0)
    inplane_deg: tuple[float, float] = (0.0, 0.0)
    distance_ratio: tuple[float, float] = (0.65, 0.95)
    fov_deg: float = BLENDER_DEFAULT_FOV_DEG
    margin: float = 1.05

    def __post_init__(self):
        for name in ("azimuth_deg", "elevation_deg", "inplane_deg", "distance_ratio"):
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(f"{name}: need finite low <= high, got {low}, {high}")
        if self.inplane_deg != (0.0, 0.0):
            raise ValueError("in-plane rotation other than 0 is not supported (the reference "
                             "view frame has none)")
        if not 0.0 < self.distance_ratio[0]:
            raise ValueError("distance_ratio must be positive")
        if not 1.0 <= self.fov_deg < 170.0:
            raise ValueError(f"fov_deg must be in [1, 170), got {self.fov_deg}")
        if self.margin < 1.0:
            raise ValueError("margin must be >= 1")

    def max_distance(self) -> float:
        """Distance for ratio 1: at the smallest ratio the unit sphere still fits the image.

        A sphere of radius 1 seen from distance d subtends a half angle asin(1/d); it fits a
        square image when that is at most half the field of view.
        """
        half = math.radians(self.fov_deg) / 2.0
        return self.margin / (math.sin(half) * self.distance_ratio[0])


@dataclass(frozen=True)
class View:
    """One sampled view: the 3D-R2N2 metadata and the pinhole camera derived from it.

    Attributes:
        azimuth, elevation, inplane: degrees.
        distance_ratio: ratio to ``max_distance``.
        fov: horizontal field of view, degrees.
        distance: camera-to-origin distance in object units (radius 1).
        K: (3, 3) float64 intrinsics. R: (3, 3) float64, t: (3,) float64 world->camera.
        width, height: image size in pixels.
    """

    azimuth: float
    elevation: float
    inplane: float
    distance_ratio: float
    fov: float
    distance: float
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def metadata_line(self) -> str:
        """The 5-column ``rendering_metadata.txt`` line: az el inplane ratio fov."""
        return (f"{self.azimuth:.6f} {self.elevation:.6f} {self.inplane:.6f} "
                f"{self.distance_ratio:.6f} {self.fov:.6f}")

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the world frame."""
        return -self.R.T @ self.t

    def to_json(self) -> dict:
        return {
            "azimuth": self.azimuth, "elevation": self.elevation, "inplane": self.inplane,
            "distance_ratio": self.distance_ratio, "fov": self.fov, "distance": self.distance,
            "K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
            "width": self.width, "height": self.height,
        }

    @classmethod
    def from_json(cls, d: dict) -> "View":
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {k: d[k] for k in fields}
        for k in ("K", "R", "t"):
            kw[k] = np.asarray(kw[k], dtype=np.float64)
        return cls(**kw)


def rot_y(theta: float) -> np.ndarray:
    """The reference code's ``Ry(t) = [[c,0,-s],[0,1,0],[s,0,c]]``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def rot_x(theta: float) -> np.ndarray:
    """The reference code's ``Rx(t) = [[1,0,0],[0,c,-s],[0,s,c]]``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def reference_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3, 3) world -> view-frame rotation of the ShapeNet-ViPC loaders.

    The reference applies ``p @ Ry(pi - az).T`` then ``@ Rx(el).T``; as a matrix acting on column
    vectors that is ``Rx(el) @ Ry(pi - az)``.
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return rot_x(el) @ rot_y(math.pi - az)


def to_view_frame(points: np.ndarray, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Move (N, 3) world points into a view frame, exactly as the reference loader does."""
    return points @ reference_rotation(azimuth_deg, elevation_deg).T


def intrinsics(fov_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with square pixels, the horizontal fov across the full width, centred."""
    f = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def scale_intrinsics(K, sx: float, sy: float | None = None):
    """Intrinsics of the same camera once its image is resized by ``sx`` across and ``sy`` down
    (default ``sx``). Pixel centres sit at integers, so a resize maps u -> sx (u + 0.5) - 0.5.

    Args:
        K: (..., 3, 3) float, a numpy array or a torch tensor (no torch import needed here).
    Returns:
        (..., 3, 3) new array of K's kind (numpy: float64; torch: K's dtype and device).
    """
    sy = sx if sy is None else sy
    K = K.clone() if hasattr(K, "clone") else np.array(K, dtype=np.float64)
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def world_to_camera(azimuth_deg: float, elevation_deg: float, distance: float):
    """R (3, 3), t (3,) of the camera of a view, in the convention of the module docstring:
    the view frame turned to OpenCV axes, the camera ``distance`` away on its +z axis."""
    return GL_TO_CV @ reference_rotation(azimuth_deg, elevation_deg), np.array([0.0, 0.0, distance])


def make_view(azimuth: float, elevation: float, distance_ratio: float, sampling: CameraSampling,
              width: int, height: int) -> View:
    """The camera for one metadata line, in the convention of the module docstring."""
    distance = distance_ratio * sampling.max_distance()
    R, t = world_to_camera(azimuth, elevation, distance)
    return View(azimuth=float(azimuth), elevation=float(elevation), inplane=0.0,
                distance_ratio=float(distance_ratio), fov=float(sampling.fov_deg),
                distance=float(distance), K=intrinsics(sampling.fov_deg, width, height),
                R=R, t=t, width=width, height=height)


def sample_views(rng: np.random.Generator, count: int, sampling: CameraSampling,
                 width: int, height: int) -> list[View]:
    """Draw ``count`` views uniformly in the sampling ranges."""
    az = rng.uniform(*sampling.azimuth_deg, size=count)
    el = rng.uniform(*sampling.elevation_deg, size=count)
    ratio = rng.uniform(*sampling.distance_ratio, size=count)
    return [make_view(a, e, r, sampling, width, height) for a, e, r in zip(az, el, ratio)]


def parse_metadata_line(line: str) -> tuple[float, float, float, float, float]:
    """Parse one ``rendering_metadata.txt`` line into (az, el, inplane, ratio, fov)."""
    values = [float(x) for x in line.split()]
    if len(values) != 5 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"expected 5 finite numbers, got {line!r}")
    return tuple(values)  # type: ignore[return-value]


def project(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    """Project (N, 3) points; returns (N, 2) pixel coordinates (u, v) and (N,) camera z."""
    cam = points @ R.T + t
    z = cam[:, 2]
    uv = cam[:, :2] / z[:, None] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (OpenCV axes: x right, y down, z forward) of a depth map's pixels,
    the inverse of :func:`project` (pixel centres at integer coordinates).

    Args:
        depth: (H, W) float camera z, <= 0 or non-finite where there is no measurement.
        K: (3, 3) intrinsics (skew honoured).
        mask: (H, W) bool, the pixels to keep (default: every measured one).
    Returns:
        (N, 3) float64, rows in row-major pixel order.
    """
    keep = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        keep &= mask
    v, u = np.nonzero(keep)
    z = depth[v, u].astype(np.float64)
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x * z, y * z, z], axis=1)


def pixel_rays(K: np.ndarray, R: np.ndarray, t: np.ndarray, pixels: np.ndarray):
    """World-space rays through pixel positions.

    Args:
        pixels: (M, 2) float (u, v) positions; pixel centres are integers.
    Returns:
        origin (3,), unit directions (M, 3), and (M,) the camera-z of a unit step along each ray
        (so depth z = hit distance * z_per_unit).
    """
    d_cam = np.stack([(pixels[:, 0] - K[0, 2]) / K[0, 0], (pixels[:, 1] - K[1, 2]) / K[1, 1],
                      np.ones(len(pixels))], axis=1)
    norm = np.linalg.norm(d_cam, axis=1)
    d_cam /= norm[:, None]
    return -R.T @ t, d_cam @ R, 1.0 / norm


def camera_in_frame(R: np.ndarray, t: np.ndarray, rotation: np.ndarray, offset: np.ndarray,
                    scale: float):
    """Express a camera in a frame where points are ``p' = (rotation @ p - offset) / scale``.

    Projection is unchanged (pixels are scale-invariant); camera z is divided by ``scale``.
    Returns (R', t') so that ``R' @ p' + t' = (R @ p + t) / scale``.
    """
    R2 = R @ rotation.T
    return R2, (R2 @ offset + t) / scale
