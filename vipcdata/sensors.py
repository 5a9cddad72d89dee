"""Depth-sensor models: a clean depth map in, the partial a depth camera would give out.

:meth:`SensorModel.apply` turns one view's exact depth map (camera z, object units, 0 = no
surface) into camera-frame points with the errors of a structured-light or active-stereo
camera: axial noise growing with z^2, lateral jitter, disparity quantisation, dropout at grazing
incidence and at depth discontinuities, and flying pixels at silhouette edges.
:func:`sensor_partial` makes a view's partial from its depth map as stored, measuring only the
pixels it needs; `vipc generate --sensor NAME --partial-method depth` uses it for every view
(seeded per object and view, :func:`sensor_rng`), and so does the loader
(``PairConfig.sensor``, on shards of ``vipc shard --depth``), getting the same partials; without
``--sensor`` partials are the clean ones, byte for byte.

Units: the sensor's parameters are in metres and in the real sensor's pixels; an object unit
(the normalised object's radius) is ``metres_per_unit`` metres, so a chair of radius 0.5 m seen
from 1.5-2 units stands 0.75-1 m from the camera, inside both presets' working ranges.

Sources of the presets' numbers (facts; the dropout and flying-pixel rates are our choices to
make the effects visible, not measurements):

* ``kinect-like`` (Kinect v1, structured light): axial sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2
  and lateral sigma ~0.8 px for incidence below ~60-70 deg (Nguyen, Izadi, Lovell, "Modeling
  Kinect sensor noise for improved 3D reconstruction and tracking", 3DIMPVT 2012); disparity in
  steps of 1/8 px with a 7.5 cm baseline and a ~580 px focal length (Khoshelham, Elberink,
  "Accuracy and resolution of Kinect depth data", Sensors 2012).
* ``realsense-like`` (RealSense D400, active stereo): depth RMS error = z^2 x subpixel / (focal x
  baseline) with ~0.08 px subpixel RMS, 50 mm baseline (D435) and a ~424 px focal length at
  848 px width and ~90 deg horizontal fov; disparity in 1/32 px steps (Intel's D400 whitepapers
  on depth camera tuning and the D400 datasheet).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .images import decode_depth


@dataclass(frozen=True)
class SensorModel:
    """A depth camera's errors (all off by default: :meth:`apply` is then back-projection).

    Attributes:
        name: preset name or ``custom``.
        metres_per_unit: metres in one object unit.
        axial_a_m, axial_b_per_m, axial_z0_m: axial noise sigma = a + b (z - z0)^2 (metres).
        stereo_focal_px, stereo_baseline_m: the real sensor's focal length and baseline, for
            the disparity-based terms below.
        stereo_subpixel_px: disparity RMS error; adds sigma = z^2 subpixel / (focal baseline).
        disparity_step_px: disparity quantisation step (0: none).
        lateral_sigma_px: jitter of each measurement's pixel position (image pixels).
        grazing_deg: (start, end): dropout probability grows linearly from 0 to 1 between these
            angles between the surface normal and the viewing ray (pixels with a missing
            4-neighbour have no normal and are left to ``edge_dropout`` / flying pixels).
        edge_jump_m: a 4-neighbour this much nearer or farther marks a depth discontinuity.
        edge_dropout: probability that a pixel at a discontinuity or silhouette edge is lost.
        flying_fraction: probability that a kept silhouette-edge pixel becomes a flying pixel.
        flying_extent_m: a flying pixel moves back along its ray by U(0, this).
    """

    name: str = "custom"
    metres_per_unit: float = 0.5
    axial_a_m: float = 0.0
    axial_b_per_m: float = 0.0
    axial_z0_m: float = 0.0
    stereo_focal_px: float = 580.0
    stereo_baseline_m: float = 0.075
    stereo_subpixel_px: float = 0.0
    disparity_step_px: float = 0.0
    lateral_sigma_px: float = 0.0
    grazing_deg: tuple[float, float] = (90.0, 90.0)
    edge_jump_m: float = math.inf
    edge_dropout: float = 0.0
    flying_fraction: float = 0.0
    flying_extent_m: float = 0.0

    def __post_init__(self):
        if not self.metres_per_unit > 0 or not self.stereo_focal_px > 0 \
                or not self.stereo_baseline_m > 0:
            raise ValueError("metres_per_unit, stereo_focal_px and stereo_baseline_m must be > 0")
        for name in ("edge_dropout", "flying_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        lo, hi = self.grazing_deg
        if not 0 <= lo <= hi <= 90:
            raise ValueError("grazing_deg must be (start, end) with 0 <= start <= end <= 90")

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["grazing_deg"] = list(self.grazing_deg)
        d["edge_jump_m"] = None if math.isinf(self.edge_jump_m) else self.edge_jump_m
        return d

    @classmethod
    def from_json(cls, d: dict) -> "SensorModel":
        d = dict(d)
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown sensor parameters {sorted(unknown)}")
        if "grazing_deg" in d:
            d["grazing_deg"] = tuple(d["grazing_deg"])
        if d.get("edge_jump_m", 0) is None:
            d["edge_jump_m"] = math.inf
        return cls(**d)

    def apply(self, depth: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What the sensor measures of every pixel of a view (the closed forms' reference;
        :func:`sensor_partial` measures only as many pixels as a partial needs).

        Args:
            depth: (H, W) float exact camera z in object units, 0 where no surface.
            K: (3, 3) intrinsics of the view (no skew).
            rng: the view's generator.
        Returns:
            (M, 3) float64 camera-frame points (OpenCV axes), object units, in pixel order;
            M <= pixels hit.
        """
        padded = np.pad(np.where(depth > 0, depth, 0.0), 1)
        rows, cols = np.nonzero(depth > 0)
        near = np.stack([padded[rows, cols + 1], padded[rows + 2, cols + 1],
                         padded[rows + 1, cols], padded[rows + 1, cols + 2]])
        return self.measure(depth[rows, cols], near, rows, cols, K, rng)

    def measure(self, here: np.ndarray, near: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The measurements of some pixels of a view, each independent of the others given the
        depth map, so any subset of pixels can be measured alone.

        Args:
            here: (M,) float exact camera z of the pixels (object units, > 0).
            near: (4, M) float their 4-neighbours' z (up, down, left, right), 0 where there is
                no surface or no pixel.
            rows, cols: (M,) int the pixels' image coordinates.
            K: (3, 3) intrinsics. rng: the generator every random number comes from.
        Returns:
            (M', 3) float64 camera-frame points of the pixels kept, in the order given.
        """
        here, near = here.astype(np.float64), near.astype(np.float64)
        silhouette = (near <= 0).any(axis=0)
        keep = np.ones(len(here), bool)
        if self.grazing_deg[0] < 90:
            # A pixel with a missing neighbour has no normal: its fate is the edge terms'
            # (dropout, flying pixels), or flying pixels could never survive a grazing test.
            angle = np.where(silhouette, 0.0, incidence_deg(here, near, rows, cols, K))
            lo, hi = self.grazing_deg
            keep &= rng.random(len(here)) * max(hi - lo, 1e-9) >= angle - lo  # p = ramp(angle)
        if self.edge_dropout > 0:
            jump = self.edge_jump_m / self.metres_per_unit
            edge = silhouette | (np.abs(near - here) > jump).any(axis=0)
            keep &= ~(edge & (rng.random(len(here)) < self.edge_dropout))
        # Dropout decided: the rest of the model only for the pixels kept.
        z, silhouette = here[keep] * self.metres_per_unit, silhouette[keep]  # metres from here
        u, v = cols[keep].astype(np.float64), rows[keep].astype(np.float64)
        n = len(z)
        if self.flying_fraction > 0:
            fly = silhouette & (rng.random(n) < self.flying_fraction)
            z = z + fly * rng.uniform(0.0, self.flying_extent_m, n)
        sigma = self.axial_a_m + self.axial_b_per_m * (z - self.axial_z0_m) ** 2 + \
            z * z * self.stereo_subpixel_px / (self.stereo_focal_px * self.stereo_baseline_m)
        if np.any(sigma > 0):
            z = z + rng.standard_normal(n) * sigma
        if self.disparity_step_px > 0:
            fb = self.stereo_focal_px * self.stereo_baseline_m
            step = self.disparity_step_px
            z = fb / np.maximum(np.round(fb / np.maximum(z, 1e-9) / step), 1.0) / step
        if self.lateral_sigma_px > 0:
            jitter = rng.standard_normal((2, n)) * self.lateral_sigma_px
            u, v = u + jitter[0], v + jitter[1]
        ok = z > 0
        z = z[ok] / self.metres_per_unit
        x = (u[ok] - K[0, 2]) / K[0, 0] * z
        y = (v[ok] - K[1, 2]) / K[1, 1] * z
        return np.stack([x, y, z], axis=1)


# Pixels measured first: this many times the points asked for (the presets keep 70-95% of a
# view's pixels, thin parts being mostly edges); then more at the yield seen, if short.
DRAW_MARGIN = 1.35


def sensor_partial(model: SensorModel, code: np.ndarray, near: float, far: float,
                   K: np.ndarray, R: np.ndarray, t: np.ndarray, count: int,
                   rng: np.random.Generator, at: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, int]:
    """The partial of exactly ``count`` points that ``model`` measures of one view's stored
    depth map, every random number (noise, dropout, which pixels, repeats) from ``rng``.

    Statistically the same as measuring every pixel and keeping a random ``count``-subset of
    the measurements (all of them plus random repeats when fewer), for O(count) work: pixels
    are measured in a random order (only as many as it takes, each with its 4-neighbours) and
    the first ``count`` kept are the partial; as each pixel's fate is independent of the order,
    they are a uniform subset of what the whole map would give. The order is drawn over the
    covered pixels in pixel order, so the whole map or any crop of it holding its surface
    (``at`` saying where) gives the same partial.

    Args:
        code: (h, w) uint16 depth codes (:func:`vipcdata.images.encode_depth`; 0 = background)
            of the view or of a box of it holding every covered pixel.
        near, far: the view's ``depth_near`` / ``depth_far``.
        K, R, t: (3, 3), (3, 3), (3,) the view's world -> camera transform, K at the map's size.
        count: points in the partial.
        at: (y0, x0) where ``code`` sits in the view's image.
    Returns:
        (count, 3) float64 world points in random order, and how many distinct measurements
        they hold (``count`` unless the map ran out).
    Raises:
        ValueError: the map is empty or the sensor measured none of its pixels.
    """
    h, w = code.shape
    covered = np.flatnonzero(code.ravel() > 0)  # pixel order, whatever box holds them
    if len(covered) == 0:
        raise ValueError("the depth map is empty")
    order = covered[rng.permutation(len(covered))]
    padded = np.zeros((h + 2, w + 2), code.dtype)  # the neighbours beyond it are background
    padded[1:-1, 1:-1] = code
    padded, stride = padded.ravel(), w + 2
    parts, have, drawn = [], 0, 0
    k = int(count * DRAW_MARGIN) + 16
    while have < count and drawn < len(order):
        idx = order[drawn:drawn + k]
        drawn += len(idx)
        r, c = np.divmod(idx, w)
        p = (r + 1) * stride + c + 1
        z = decode_depth(padded[np.stack([p, p - stride, p + stride, p - 1, p + 1])], near, far)
        parts.append(model.measure(z[0], z[1:], r + at[0], c + at[1], K, rng))
        have += len(parts[-1])
        k = int((count - have) * DRAW_MARGIN * drawn / max(have, 1)) + 16  # at the yield seen
    if have == 0:
        raise ValueError("the sensor measured nothing in this view")
    cam = np.concatenate(parts)[:count]
    distinct = len(cam)
    if distinct < count:
        cam = np.concatenate([cam, cam[rng.integers(0, distinct, count - distinct)]])
    world = cv2.transform(cam.reshape(-1, 1, 3), np.concatenate([R.T, -R.T @ t[:, None]], 1))
    return world.reshape(-1, 3), distinct  # R^T (x - t) by cv2: SIMD, numpy's matmul is not


def sensor_rng(seed: int, synset: str, model: str, view: int) -> np.random.Generator:
    """The sensor stream of one (object, view) of a tree generated with ``seed``: what
    ``vipc generate --sensor`` draws from, so a loader applying the sensor to the tree's depth
    maps with it gets the generated partial."""
    digest = hashlib.sha256(f"{seed}/{synset}/{model}/sensor/{view}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:16], "little"))


def incidence_deg(z: np.ndarray, near: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                  K: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the surface normal and the viewing ray at pixels (rows, cols)
    of depth ``z`` (M,), the normal from central differences of the back-projected 4-neighbours
    ``near`` (4, M) (up, down, left, right; all present)."""
    # The cross product of the central differences in closed form (~10x faster than points
    # stacked into (M, 3) and np.cross / norm): with p, q the horizontal and vertical depth
    # differences and sx, sy the neighbours' depth sums over the focal lengths, the normal is
    # (-p sy, -q sx, a p sy + b q sx + sx sy) for the ray (a, b, 1), and its dot product with
    # the ray is sx sy.
    a, b = (cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]
    up, down, left, right = near
    p, q = right - left, down - up
    sx, sy = (right + left) / K[0, 0], (down + up) / K[1, 1]
    nz = a * p * sy + b * q * sx + sx * sy
    norms = np.sqrt(((p * sy) ** 2 + (q * sx) ** 2 + nz * nz) * (a * a + b * b + 1.0))
    cos = np.abs(sx * sy) / np.maximum(norms, 1e-30)
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


PRESETS = {
    "kinect-like": SensorModel(
        name="kinect-like", axial_a_m=0.0012, axial_b_per_m=0.0019, axial_z0_m=0.4,
        stereo_focal_px=580.0, stereo_baseline_m=0.075, disparity_step_px=1 / 8,
        lateral_sigma_px=0.8, grazing_deg=(70.0, 85.0), edge_jump_m=0.02, edge_dropout=0.5,
        flying_fraction=0.3, flying_extent_m=0.05),
    "realsense-like": SensorModel(
        name="realsense-like", stereo_focal_px=424.0, stereo_baseline_m=0.05,
        stereo_subpixel_px=0.08, disparity_step_px=1 / 32, lateral_sigma_px=0.5,
        grazing_deg=(75.0, 88.0), edge_jump_m=0.02, edge_dropout=0.3, flying_fraction=0.2,
        flying_extent_m=0.03),
}
SENSOR_CHOICES = ("none",) + tuple(PRESETS)


def sensor_model(spec: str) -> SensorModel | None:
    """``none`` -> None, a preset name, or a JSON file of :class:`SensorModel` fields."""
    if spec in ("none", "", None):
        return None
    if spec in PRESETS:
        return PRESETS[spec]
    path = Path(spec)
    if not path.suffix == ".json":
        raise ValueError(f"--sensor must be one of {SENSOR_CHOICES} or a .json file, got {spec!r}")
    try:
        return SensorModel.from_json({"name": "custom", **json.loads(path.read_text())})
    except (OSError, ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a sensor model ({e})") from None
