"""Depth-sensor models: a clean depth map in, the partial a depth camera would give out.

:meth:`SensorModel.apply` turns one view's exact depth map (camera z, object units, 0 = no
surface) into camera-frame points with the errors of a structured-light or active-stereo
camera: axial noise growing with z^2, lateral jitter, disparity quantisation, dropout at grazing
incidence and at depth discontinuities, and flying pixels at silhouette edges.
:func:`sensor_partial` makes a view's partial from its depth map as stored, measuring only the
pixels it needs; `vipc generate --sensor NAME --partial-method depth` uses it for every view
(seeded per object and view, :func:`sensor_key`), and so does the loader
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

from .images import DEPTH_LEVELS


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

    def axial_polynomial(self) -> tuple[float, float, float]:
        """(c2, c1, c0): the axial sigma a + b (z - z0)^2 + z^2 subpixel / fb (metres) as
        (c2 z + c1) z + c0 in object units for z in object units (Horner's rule)."""
        mpu = self.metres_per_unit
        fb = self.stereo_focal_px * self.stereo_baseline_m
        return ((self.axial_b_per_m + self.stereo_subpixel_px / fb) * mpu,
                -2.0 * self.axial_b_per_m * self.axial_z0_m,
                (self.axial_a_m + self.axial_b_per_m * self.axial_z0_m ** 2) / mpu)

    def disparity_levels(self) -> float:
        """Disparity steps times z (object units): z is quantised to levels / k for whole k;
        0 without quantisation."""
        if self.disparity_step_px <= 0:
            return 0.0
        fb = self.stereo_focal_px * self.stereo_baseline_m
        return fb / self.disparity_step_px / self.metres_per_unit

    def measure(self, here: np.ndarray, near: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The measurements of some pixels of a view, each independent of the others given the
        depth map, so any subset of pixels can be measured alone: :meth:`kept`, then
        :meth:`points` of the pixels kept.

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
        a, b = (cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]
        keep = np.flatnonzero(self.kept(here, near, silhouette, a, b, K, 1.0, rng))
        return self.points(here[keep], silhouette[keep], a[keep], b[keep], K, rng)

    def kept(self, z: np.ndarray, near: np.ndarray, silhouette: np.ndarray, a: np.ndarray,
             b: np.ndarray, K: np.ndarray, unit: float, rng: np.random.Generator) -> np.ndarray:
        """Which pixels survive grazing and edge dropout: (M,) bool.

        Args:
            z: (M,) float camera z of the pixels, near: (4, M) float of their 4-neighbours (up,
                down, left, right; any value where one is missing), both in steps of ``unit``
                object units (the incidence is scale-free).
            silhouette: (M,) bool: a neighbour is missing.
            a, b: (M,) float the pixels' rays, x / z and y / z.
            K: (3, 3) intrinsics. rng: where the random decisions come from.
        """
        keep = np.ones(len(z), bool)
        lo, hi = self.grazing_deg
        graze = edge = np.empty(0, np.intp)
        if lo < 90:
            # Pixels facing the camera closer than the ramp's start always stay: only the
            # others need their angle, and a random number.
            with np.errstate(divide="ignore", invalid="ignore"):  # silhouettes: not used
                inv = inv_cos2_incidence(near, a, b, K)
            graze = np.flatnonzero((inv > 1.0 / math.cos(math.radians(lo)) ** 2) & ~silhouette)
        if self.edge_dropout > 0:
            jump = self.edge_jump_m / self.metres_per_unit / unit
            edge = np.flatnonzero(silhouette | (np.abs(near - z) > jump).any(axis=0))
        u = rng.random(len(graze) + len(edge), np.float32)  # one draw for every decision
        if len(graze):
            angle = np.degrees(np.arccos(np.sqrt(1.0 / inv[graze])))
            keep[graze[u[:len(graze)] * max(hi - lo, 1e-9) < angle - lo]] = False  # ramp(angle)
        if len(edge):
            keep[edge[u[len(graze):] < self.edge_dropout]] = False
        return keep

    def points(self, z: np.ndarray, silhouette: np.ndarray, a: np.ndarray, b: np.ndarray,
               K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """What the sensor measures of pixels it keeps: flying pixels, axial noise, disparity
        quantisation, lateral jitter, back-projection.

        Args:
            z: (M,) float exact camera z (object units), silhouette: (M,) bool, a, b: (M,) float
                the rays (x / z, y / z) of the pixels. K: (3, 3) intrinsics. rng: the noise's.
        Returns:
            (M', 3) camera-frame points in the dtype of ``z``, M' <= M (noise may push z <= 0).
        """
        n, mpu = len(z), self.metres_per_unit
        fly = np.flatnonzero(silhouette) if self.flying_fraction > 0 else np.empty(0, np.intp)
        c2, c1, c0 = self.axial_polynomial()
        axial = bool(c2 or c1 or c0)
        lateral = self.lateral_sigma_px > 0
        normals = n * (axial + 2 * lateral)
        f = len(fly)
        u = rng.random(2 * f + 2 * (-(-normals // 2)), np.float32)  # one draw for all noise
        if f:
            z = z.copy()
            z[fly] += np.where(u[:f] < self.flying_fraction,
                               u[f:2 * f] * (self.flying_extent_m / mpu), 0.0)
        g = gaussians(u[2 * f:])
        if axial:
            z = z + g[:n] * ((c2 * z + c1) * z + c0)
        levels = self.disparity_levels()
        quantised = levels > 0
        if quantised:
            z = levels / np.maximum(np.round(levels / np.maximum(z, 1e-9)), 1.0)
        if lateral:
            jitter = g[n * axial:normals].reshape(2, n)
            a = a + jitter[0] * (self.lateral_sigma_px / K[0, 0])
            b = b + jitter[1] * (self.lateral_sigma_px / K[1, 1])
        if axial and not quantised:  # noise may have pushed z through 0 (quantised z is > 0)
            ok = z > 0
            z, a, b = z[ok], a[ok], b[ok]
        out = np.empty((len(z), 3), z.dtype)
        np.multiply(a, z, out=out[:, 0])
        np.multiply(b, z, out=out[:, 1])
        out[:, 2] = z
        return out


def kernel_params(model: SensorModel, near: float, far: float) -> np.ndarray:
    """(N_PARAMS,) float64: ``model``'s parameters for a view whose codes span [near, far], in
    the units :func:`vipcdata.sensor_kernel.measure_view` works in (depth steps for dropout,
    object units for the noise)."""
    from . import sensor_kernel as sk

    p = np.zeros(sk.N_PARAMS)
    step = (far - near) / DEPTH_LEVELS
    mpu = model.metres_per_unit
    lo, hi = model.grazing_deg
    p[sk.STEP], p[sk.OFFSET] = step, near / step - 1.0  # z = near + (code - 1) step
    p[sk.GRAZE_LO], p[sk.GRAZE_HI] = lo, hi
    p[sk.GRAZE_INV_COS2] = 1.0 / math.cos(math.radians(lo)) ** 2 if lo < 90 else math.inf
    p[sk.JUMP] = model.edge_jump_m / mpu / step
    p[sk.EDGE_DROPOUT] = model.edge_dropout
    p[sk.FLY_FRACTION], p[sk.FLY_EXTENT] = model.flying_fraction, model.flying_extent_m / mpu
    p[sk.AXIAL_C2], p[sk.AXIAL_C1], p[sk.AXIAL_C0] = model.axial_polynomial()
    p[sk.DISPARITY_LEVELS] = model.disparity_levels()
    p[sk.LATERAL_PX] = model.lateral_sigma_px
    return p


def sensor_partial(model: SensorModel, code: np.ndarray, near: float, far: float,
                   K: np.ndarray, R: np.ndarray, t: np.ndarray, count: int, key: int,
                   at: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, int]:
    """The partial of exactly ``count`` points that ``model`` measures of one view's stored
    depth map, every random number (noise, dropout, which pixels, repeats) from the stream
    ``key``.

    Statistically the same as measuring every pixel and keeping a random ``count``-subset of
    the measurements (all of them plus random repeats when fewer), measuring O(count) pixels:
    pixels are measured in a random order, only as many as it takes, and the first ``count``
    kept are the partial; as each pixel's fate is independent of the order, they are a
    uniform subset of what the whole map would give. The order is drawn over the covered
    pixels in pixel order, so the whole map or any crop of it holding its surface (``at``
    saying where) gives the same partial. One compiled pass
    (:func:`vipcdata.sensor_kernel.measure_view`).

    Args:
        code: (h, w) uint16 depth codes (:func:`vipcdata.images.encode_depth`; 0 = background)
            of the view or of a box of it holding every covered pixel.
        near, far: the view's ``depth_near`` / ``depth_far``.
        K, R, t: (3, 3), (3, 3), (3,) the view's world -> camera transform, K at the map's size.
        count: points in the partial.
        key: the view's stream (:func:`sensor_key`), any integer (taken modulo 2**64).
        at: (y0, x0) where ``code`` sits in the view's image.
    Returns:
        (count, 3) float32 world points in random order, and
        how many distinct measurements they hold (``count`` unless the map ran out).
    Raises:
        ValueError: the map is empty or the sensor measured none of its pixels.
    """
    from .sensor_kernel import measure_view

    out = np.empty((count, 3), np.float32)
    distinct = measure_view(np.ascontiguousarray(code, np.uint16), int(at[0]), int(at[1]),
                            int(count), np.uint64(key % 2 ** 64), kernel_params(model, near, far),
                            np.asarray(K, np.float64), np.asarray(R, np.float64),
                            np.asarray(t, np.float64), out)
    if distinct < 0:
        raise ValueError("the depth map is empty")
    if distinct == 0:
        raise ValueError("the sensor measured nothing in this view")
    return out, int(distinct)


def rotate_points(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) float32: ``points`` (N, 3) float32 turned by ``rotation`` (3, 3), how generation
    and the loader alike move sensor partials into the view frame (cv2 stays in float32 with SIMD,
    where numpy's matmul promotes them to float64)."""
    return cv2.transform(points.reshape(-1, 1, 3), rotation).reshape(-1, 3)


def gaussians(u: np.ndarray) -> np.ndarray:
    """(2 (n // 2),) standard normals from (n,) float32 uniforms on [0, 1), by Box-Muller in
    float32, cheaper than ``Generator.standard_normal`` in float64 (|x| < 5.8 from 24-bit uniforms)."""
    m = len(u) // 2
    r = np.sqrt(np.log(1.0 - u[:m]) * np.float32(-2.0))  # 1 - u in (0, 1]
    theta = u[m:2 * m] * np.float32(2.0 * math.pi)
    out = np.empty((2, m), np.float32)
    np.cos(theta, out=out[0])
    np.sin(theta, out=out[1])
    out *= r
    return out.ravel()


def sensor_key(seed: int, synset: str, model: str, view: int) -> int:
    """The sensor stream of one (object, view) of a tree generated with ``seed``: what
    ``vipc generate --sensor`` measures with, so a loader applying the sensor to the tree's
    depth maps with it gets the generated partial (a 64-bit key from SHA-256)."""
    digest = hashlib.sha256(f"{seed}/{synset}/{model}/sensor/{view}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def inv_cos2_incidence(near: np.ndarray, a: np.ndarray, b: np.ndarray,
                       K: np.ndarray) -> np.ndarray:
    """1 / cos^2 of the angle between the surface normal and the viewing ray (M,), the normal
    from central differences of the back-projected 4-neighbours ``near`` (4, M) (up, down,
    left, right; all present, any common scale) at pixels whose rays are (a, b, 1)."""
    # The cross product of the central differences in closed form (no (M, 3) stacks for
    # np.cross and norm): scaled so that its dot product with the ray
    # is 1, the normal is (-P, -Q, 1 + a P + b Q), P = fx (right - left) / (right + left) and
    # Q = fy (down - up) / (down + up).
    g = (near[1::2] - near[0::2]) / (near[1::2] + near[0::2])  # (down - up, right - left) / sums
    g *= np.array([[K[1, 1]], [K[0, 0]]], g.dtype)
    q, p = g
    t = 1.0 + a * p + b * q
    return (p * p + q * q + t * t) * (1.0 + a * a + b * b)


def incidence_deg(z: np.ndarray, near: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                  K: np.ndarray) -> np.ndarray:
    """Angle (degrees) between the surface normal and the viewing ray at pixels (rows, cols)
    of depth ``z`` (M,), the normal from central differences of the back-projected 4-neighbours
    ``near`` (4, M) (up, down, left, right; all present): see :func:`inv_cos2_incidence`."""
    a, b = (cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]
    inv = inv_cos2_incidence(np.asarray(near, np.float64), a, b, K)
    return np.degrees(np.arccos(np.minimum(np.sqrt(1.0 / inv), 1.0)))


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
