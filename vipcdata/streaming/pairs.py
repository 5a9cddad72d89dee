"""Training pairs from object samples: view pairing, the views' frames, cameras and images, and
the resampling of clouds.

A pair (partial view p, image view i) of one object becomes, in order (the reference loader's):

1. the partial of view p is moved into view i's frame (``Rx(el_i) Ry(pi - az_i)`` after undoing
   ``Rx(el_p) Ry(pi - az_p)``, in float64); the GT is view i's complete cloud, already there;
2. both are normalised by the GT: subtract the GT mean, divide by the GT's largest norm;
3. the partial is brought to N points: ``random`` (subset, or all points plus random repeats),
   ``fps`` (farthest point sampling, batched in torch at collation) or ``repeat`` (the
   reference's ``np.repeat`` up to N, then the first N);
4. the image of view i becomes (3, S, S) float RGB in [0, 1] on the chosen background, with its
   silhouette and its camera (K, R, t) expressed in the same normalised frame as the clouds
   (:func:`vipcdata.cameras.camera_in_frame`): projecting the GT with it lands on the silhouette;
   image realism (:class:`vipcdata.streaming.realism.PairRealism`) composites and changes it,
   in uint8.

Here an object's pairs are drawn (:func:`expand`: cheap :class:`PairSpec` s, materialised by
:func:`make_pair` with the random choices of step 3); the arithmetic of steps 1, 2 and 4 is done
for a whole batch at once by :func:`vipcdata.streaming.collate.collate_pairs`, which also makes
the batch (THE CONTRACT).
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from ..cameras import reference_rotation, rot_x, rot_y, scale_intrinsics
from ..images import resize_image
from ..sensors import SensorModel, rotate_points, sensor_key, sensor_partial
from ..storage.errors import SampleError
from ..storage.payloads import to_planes
from ..storage.sample import ObjectSample
from ..storage.tree import ReleaseCameras

POLICIES = ("random", "aligned")
SENSOR_NOISE = ("fixed", "per-epoch")
SAMPLINGS = ("random", "fps", "repeat")
BACKGROUNDS = ("black", "white", "drop")
REFERENCE_POINTS = 3500


@dataclass(frozen=True)
class PairConfig:
    """How object samples become training pairs.

    Attributes:
        policy: ``random`` (image + GT from a uniformly drawn view, any view including the
            partial's own: the reference default) or ``aligned`` (same view).
        points: N, points of the output partial.
        sampling: ``random``, ``fps`` or ``repeat`` (see the module docstring).
        gt_points: resample the GT to this many points the same way (0: keep the stored count).
        image_size: output image side (0: as stored, 224 for ``vipc shard`` defaults); K follows.
        background: for RGBA images, composite on ``black`` or ``white``, or ``drop`` the alpha
            channel and keep the stored colour (the reference). RGB images are used as they are.
        alpha_threshold: without stored silhouettes, silhouette = alpha >= this (0..255).
        black_threshold: without silhouettes and alpha, silhouette = any channel > this.
        release_cameras: how cameras are made for samples without ``cameras.json``.
        sensor: a depth-sensor model (:mod:`vipcdata.sensors`): the partial of view p is what
            it measures of the view's stored depth map (shards of ``vipc shard --depth``), in
            view p's frame like a stored partial, with the stored partial's point count; None:
            the stored partial.
        sensor_noise: ``fixed``: the sensor's random numbers are those `vipc generate --sensor`
            draws for the (object, view) with the tree's seed, so a clean tree's depth shards
            give the partials of a ``--sensor`` tree, the same every epoch (evaluation);
            ``per-epoch``: fresh ones for every pair drawn (an augmentation for training).
        stored_partial_points: K > 0 adds ``partial_stored`` (B, K, 3) to each batch: the
            partial as stored (every point, before step 3), in the same frame and
            normalisation, brought to K points deterministically (:func:`stored_partial_indices`).
            Evaluation scores it as the do-nothing completion: the partial as a user has it,
            not the network's resampled input. 0: not made (training).
    """

    policy: str = "random"
    points: int = 2048
    sampling: str = "random"
    gt_points: int = 0
    image_size: int = 224
    background: str = "black"
    alpha_threshold: int = 128
    black_threshold: int = 0
    release_cameras: ReleaseCameras = field(default_factory=ReleaseCameras)
    sensor: SensorModel | None = None
    sensor_noise: str = "fixed"
    stored_partial_points: int = 0

    def __post_init__(self):
        if self.sensor_noise not in SENSOR_NOISE:
            raise ValueError(f"sensor_noise must be one of {SENSOR_NOISE}, got "
                             f"{self.sensor_noise!r}")
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.sampling not in SAMPLINGS:
            raise ValueError(f"sampling must be one of {SAMPLINGS}, got {self.sampling!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {self.background!r}")
        if self.points < 1 or self.gt_points < 0 or self.image_size < 0 or self.stored_partial_points < 0:
            raise ValueError("points must be >= 1, gt_points, image_size and stored_partial_points >= 0")

    @classmethod
    def reference(cls, **overrides) -> "PairConfig":
        """The reference loader's pairing and preprocessing: partial from the listed view, image
        and GT from a random view, partial repeated up to 3,500 points, alpha dropped, no mean/std
        normalisation. (137 px images are resized with the reference's filter, Pillow's
        bilinear: see :func:`vipcdata.images.resize_image`.)"""
        kw = dict(policy="random", points=REFERENCE_POINTS, sampling="repeat", background="drop")
        kw.update(overrides)
        return cls(**kw)


def derive_seed(*parts) -> int:
    """A 63-bit seed from any parts (stable across processes and runs)."""
    digest = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def stored_partial_indices(n: int, count: int) -> np.ndarray | None:
    """How a stored partial of n points becomes ``count`` points for ``partial_stored``:
    None when n >= count (farthest point sampling from index 0, the protocol's FPS, done
    batched at collation; n == count keeps every point in order), else ``arange(count) % n``:
    the cloud tiled, every stored point ``count // n`` or ``count // n + 1`` times (no point
    dropped, multiplicities within one of each other; the reference's in-place ``np.repeat`` then first-N keeps only
    the first ceil(count / r) points, r = count // n + 1, dropping the last ones of most
    partials)."""
    return None if n >= count else np.arange(count) % n


def _resample_indices(n: int, count: int, method: str, rng) -> np.ndarray:
    """Indices bringing n points to ``count``; ``rng()`` gives the Generator, called only when
    random numbers are drawn."""
    if method == "repeat":  # the reference: each point repeated in place, then the first N
        return np.repeat(np.arange(n), count // n + 1)[:count] if n < count else np.arange(count)
    if n == count or (n > count and method == "fps"):
        return np.arange(n)
    if n > count:
        return rng().permutation(n)[:count]
    return np.concatenate([np.arange(n), rng().integers(0, n, count - n)])


class PreparedObject:
    """An object sample with the per-config state its pairs share: view rotations and cameras
    (computed on first use) and decoded views, each decoded once and dropped when the last pair
    reserved for it has taken it."""

    def __init__(self, sample: ObjectSample, cfg: PairConfig):
        self.sample, self.cfg = sample, cfg
        self.stored_size = int(sample.meta["image_size"])
        self.size = cfg.image_size or self.stored_size
        self._rot: dict[int, np.ndarray] = {}
        self._cams: dict[int, tuple] = {}
        self._views: dict[int, tuple] = {}
        self._pending: dict[int, int] = {}

    def rotation(self, v: int) -> np.ndarray:
        """(3, 3) world -> view v's frame."""
        if v not in self._rot:
            az, el = self.sample.metadata[v, :2]
            self._rot[v] = reference_rotation(float(az), float(el))
        return self._rot[v]

    def camera(self, v: int):
        """World->camera K (3, 3), R (3, 3), t (3,) float64 of view v at the output size."""
        if v not in self._cams:
            s = self.sample
            if s.K is None:
                K, R, t = self.cfg.release_cameras.cameras(s.metadata[v:v + 1], self.size)
                self._cams[v] = K[0], R[0], t[0]
            else:
                K = s.K[v] if self.size == self.stored_size else \
                    scale_intrinsics(s.K[v], self.size / self.stored_size)
                self._cams[v] = K, s.R[v], s.t[v]
        return self._cams[v]

    def reserve(self, v: int) -> None:
        self._pending[v] = self._pending.get(v, 0) + 1

    def release(self, v: int) -> None:
        left = self._pending.get(v, 1) - 1
        self._pending[v] = left
        if left <= 0:
            self._views.pop(v, None)

    def view(self, v: int):
        """View v as a pair takes it: image planes (3|4, h, w) uint8 RGB(A), straight alpha,
        cropped to the box outside which they are 0 (raw samples at their stored size: the
        stored array itself; :func:`composite` puts them on the background), the box's corner
        (y0, x0), and the silhouette: (S, S) uint8 in {0, 1} or its ``np.packbits`` rows
        (S, ceil(S / 8)) as stored (the other None)."""
        if v not in self._views:
            self._views[v] = self._decode(v)
        out = self._views[v]
        self.release(v)
        return out

    def _decode(self, v: int):
        cfg, size = self.cfg, self.size
        if size == self.stored_size:
            crop, at = self.sample.plane_crop(v)
            bits = self.sample.silhouette_bits(v)
        else:
            crop, at = to_planes(resize_image(self.sample.image(v), size)), (0, 0)
            bits = None
        sil = None
        if bits is None and self.sample.silhouettes is not None:
            sil = (resize_image(self.sample.silhouette(v), size) > 127).view(np.uint8)
        elif bits is None:  # no stored silhouettes: from alpha, or non-black RGB
            inside = crop[3] >= cfg.alpha_threshold if crop.shape[0] == 4 else \
                crop.max(axis=0) > cfg.black_threshold
            full = np.zeros((size, size), bool)
            full[at[0]:at[0] + crop.shape[1], at[1]:at[1] + crop.shape[2]] = inside
            bits = np.packbits(full, axis=-1)  # once per view, not per pair
        return crop, at, sil, bits


def _view_frame_move(meta: np.ndarray, p: int, i: int) -> np.ndarray:
    """(3, 3) float64 taking view p's frame to view i's, composed as the reference does:
    ``rotation_y(rotation_x(x, -el_p), pi + az_p)`` then ``rotation_x(rotation_y(., pi - az_i),
    el_i)`` (each ``x @ R.T``)."""
    az_p, el_p = math.radians(meta[p, 0]), math.radians(meta[p, 1])
    az_i, el_i = math.radians(meta[i, 0]), math.radians(meta[i, 1])
    return rot_x(el_i) @ rot_y(math.pi - az_i) @ rot_y(math.pi + az_p) @ rot_x(-el_p)


def make_pair(obj: PreparedObject, p: int, i: int, seed: int) -> dict:
    """One training pair as numpy arrays, before the arithmetic
    :func:`vipcdata.streaming.collate.collate_pairs` does for the whole batch at once (frames,
    normalisation, camera); randomness from ``seed``.

    Returns:
        dict: partial (M, 3) float32 in view p's frame (M = N, or all points for ``fps``),
        partial_stored (all stored points, (M0, 3), or None without
        ``cfg.stored_partial_points``),
        gt (P, 3) float32 (all points: the normalisation uses them), gt_index (indices to keep
        after normalising, or None), move (3, 3) float64 view p -> view i, image (3|4, h, w)
        uint8 RGB(A) planes (straight alpha) of the S x S image, zero outside them, image_at
        their corner (y0, x0), image_size S, silhouette (S, S) uint8 {0, 1} (None when
        silhouette_bits, its (S, ceil(S / 8)) packed rows, holds it), K, R_world, rotation
        (3, 3) and t_world (3,) float64, category, model, view_partial, view_image, fps_start.
    """
    cfg, s = obj.cfg, obj.sample
    gt = s.gt_view(i)
    part = s.partial_view(p) if cfg.sensor is None else sensor_view(obj, p, seed)
    stored = part if cfg.stored_partial_points else None
    n_pre = cfg.points if cfg.sampling != "fps" else max(cfg.points, len(part))
    n_gt = cfg.gt_points if cfg.sampling != "fps" else max(cfg.gt_points, len(gt))
    # A Generator is costly to make next to a pair's work: made on the first draw (fps_start is
    # the seed's).
    rng = functools.cache(lambda: np.random.default_rng(seed))
    if len(part) != n_pre:
        part = part[_resample_indices(len(part), n_pre, cfg.sampling, rng)]
    gt_index = None
    if cfg.gt_points and cfg.gt_points != len(gt):
        gt_index = _resample_indices(len(gt), n_gt, cfg.sampling, rng)
    # Same view: no rotation at all, so aligned pairs keep the stored coordinates.
    move = _view_frame_move(s.metadata, p, i) if p != i else np.eye(3)
    image, at, sil, bits = obj.view(i)
    K, R_w, t_w = obj.camera(i)
    return {"partial": part, "partial_stored": stored, "gt": gt, "gt_index": gt_index, "move": move, "image": image,
            "image_at": at, "image_size": obj.size, "silhouette": sil, "silhouette_bits": bits, "K": K, "R_world": R_w, "t_world": t_w,
            "rotation": obj.rotation(i), "category": s.synset, "model": s.model,
            "view_partial": p, "view_image": i, "fps_start": seed >> 33,
            "where": f"{s.source}: sample {s.key}"}


def sensor_view(obj: PreparedObject, p: int, seed: int) -> np.ndarray:
    """(N_p, 3) float32: what ``obj.cfg.sensor`` measures of view p's stored depth map, in view
    p's frame (as `vipc generate` stores partials), N_p the stored partial's point count;
    random numbers per ``cfg.sensor_noise`` (the generation's stream, or from the pair
    ``seed``)."""
    cfg, s = obj.cfg, obj.sample
    if not s.has_depth:
        raise SampleError(f"{s.source}: sample {s.key} has no depth maps, which "
                          f"PairConfig.sensor needs: re-shard the tree with `vipc shard --depth`")
    if cfg.sensor_noise == "fixed":
        key = sensor_key(s.meta["generation_seed"], s.synset, s.model, p)
    else:
        key = derive_seed(seed, "sensor")
    code, at = s.depth_codes(p)
    near, far = s.depth_range(p)
    try:
        world, _ = sensor_partial(cfg.sensor, code, near, far, s.depth_camera(p), s.R[p], s.t[p],
                                  int(s.meta["partial_counts"][p]), key, at)
    except ValueError as e:
        raise SampleError(f"{s.source}: sample {s.key} view {p:02d}: {e}") from None
    return rotate_points(world, obj.rotation(p))  # as generate.py moves them


def check_depth(shard_config: dict, where, pairs: PairConfig) -> None:
    """Refuse a sensor (``pairs.sensor``) on shards written without depth maps, before any is
    read (``shard_config``: the ``vipc shard`` options of a manifest or HDF5 file)."""
    if pairs.sensor is not None and not shard_config.get("depth"):
        raise ValueError(f"{where}: these shards hold no depth maps, which PairConfig.sensor "
                         f"needs: re-shard the tree with `vipc shard --depth`")


@dataclass
class PairSpec:
    """A pair not yet materialised: its object, views and seed (cheap to skip)."""

    obj: PreparedObject
    p: int
    i: int
    seed: int

    def make(self) -> dict:
        return make_pair(self.obj, self.p, self.i, self.seed)

    def skip(self) -> None:
        self.obj.release(self.i)


def pair_choices(sample: ObjectSample, cfg: PairConfig, seed: int):
    """(partial views, image views, pair seeds) of an object's pairs, drawn from ``seed``: one
    pair per listed view, the image view following ``cfg.policy``."""
    rng = np.random.default_rng(seed)
    views = sample.listed_views
    images = views if cfg.policy == "aligned" else rng.integers(0, sample.views, len(views))
    return views, [int(i) for i in images], [int(x) for x in rng.integers(0, 1 << 62, len(views))]


def expand(sample: ObjectSample, cfg: PairConfig, seed: int,
           only: int | None = None) -> list[PairSpec]:
    """The pair specs of one object (see :func:`pair_choices`); ``only``: just the pair of
    that listed view (same choices as in the full expansion)."""
    obj = PreparedObject(sample, cfg)
    specs = [PairSpec(obj, int(p), i, s) for p, i, s in zip(*pair_choices(sample, cfg, seed))
             if only is None or p == only]
    for spec in specs:
        obj.reserve(spec.i)
    return specs
