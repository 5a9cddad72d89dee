"""Training pairs from object samples: view pairing, frames, normalisation, resampling, collation.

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

Batches are dicts (THE CONTRACT, docs/FORMAT.md "Loader batches"): ``partial`` (B, N, 3) float32,
``gt`` (B, P, 3) float32 (P = 2048 for the default trees, 3,500 for the public release),
``image`` (B, 3, S, S) float32 in [0, 1], ``silhouette`` (B, 1, S, S) float32 in {0, 1}, ``K``
(B, 3, 3), ``R`` (B, 3, 3), ``t`` (B, 3) float32, ``category`` list[str] (synset ids), ``model``
list[str], ``view_partial`` (B,) int64, ``view_image`` (B,) int64; with
``PairConfig.stored_partial_points`` K > 0 also ``partial_stored`` (B, K, 3) float32 and
``partial_stored_points`` (B,) int64 (how many points each had as stored).
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ..cameras import (
    camera_in_frame,
    reference_rotation,
    rot_x,
    rot_y,
    scale_intrinsics,
)
from ..geometry import farthest_point_indices
from ..images import composite, resize_image
from ..sensors import SensorModel, rotate_points, sensor_key, sensor_partial
from ..storage.codec import ObjectSample, SampleError, to_planes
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
    """One training pair as numpy arrays, before the arithmetic :func:`collate_pairs` does for
    the whole batch at once (frames, normalisation, camera); randomness from ``seed``.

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
    # A Generator costs ~12 us to make: made on the first draw (fps_start is the seed's).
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


def normalise(pairs: list[dict]):
    """The frame move and unit-sphere normalisation of a batch, vectorised when sizes agree.

    Returns:
        partials: list of (M, 3) float32 in the image view's frame, normalised;
        gts: list of (P', 3) float32 normalised (``gt_index`` applied);
        mean (B, 3) float32 and scale (B,) float32 of each GT;
        stored: list of the pairs' ``partial_stored`` moved and normalised the same way
        ((M0, 3) float32 each), or None when the pairs have none.
    """
    gts = [q["gt"] for q in pairs]
    uniform = len({len(g) for g in gts}) == 1
    groups = [np.stack(gts)] if uniform else [g[None] for g in gts]
    means, scales, normed = [], [], []
    for G in groups:  # (b, P, 3)
        mean = np.matmul(np.ones(G.shape[1], np.float32), G) / np.float32(G.shape[1])  # BLAS
        Gc = G - mean[:, None]
        scale = np.sqrt(np.einsum("bpc,bpc->bp", Gc, Gc).max(axis=1))
        means.append(mean)
        scales.append(scale)
        normed.append(Gc)
    mean, scale = np.concatenate(means), np.concatenate(scales)
    for q, s in zip(pairs, scale):
        if not s > 0:
            raise SampleError(f"{q['where']}: view {q['view_image']:02d} GT is a single point")
    for G, s in zip(normed, scales):
        np.divide(G, s[:, None, None], out=G)
    normed = [g for G in normed for g in G]
    # Rotation and normalisation as one affine map per pair, x -> (x M^T - mean) / scale, by
    # cv2.transform (SIMD; numpy's matmul over (N, 3) x (3, 3) runs a scalar loop, ~15x).
    maps = np.concatenate([np.stack([q["move"] for q in pairs]),
                           -mean.astype(np.float64)[:, :, None]], axis=2)
    maps /= scale.astype(np.float64)[:, None, None]
    partials = [_affine(q["partial"], m) for q, m in zip(pairs, maps)]
    stored = None
    if pairs[0].get("partial_stored") is not None:
        stored = [_affine(q["partial_stored"], m) for q, m in zip(pairs, maps)]
    gts = [g if q["gt_index"] is None else g[q["gt_index"]] for g, q in zip(normed, pairs)]
    return partials, gts, mean, scale, stored


def _affine(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    """(N, 3) float32 -> new (N, 3) float32 ``points @ m[:, :3].T + m[:, 3]`` (m: (3, 4))."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if not len(points):
        return points.copy()
    return cv2.transform(points.reshape(-1, 1, 3), m).reshape(-1, 3)


def _stack_points(clouds: list[np.ndarray], count: int, fps: bool, starts,
                  out: np.ndarray) -> None:
    """Fill ``out`` (B, M, 3) with the clouds stacked, or with ``fps`` reduced to ``count``
    points each by FPS (clouds of any sizes >= count; one of exactly ``count`` points is all
    of them, kept in its order: FPS would only reorder it)."""
    if not fps:
        np.stack(clouds, out=out)
        return
    big = [b for b, c in enumerate(clouds) if len(c) > count]
    for b, c in enumerate(clouds):
        if len(c) == count:
            out[b] = c
    if not big:
        return
    # Padding with copies of point 0 changes no choice: a copy never beats the original.
    m = max(len(clouds[b]) for b in big)
    pts = torch.from_numpy(np.stack([np.concatenate([clouds[b], np.repeat(
        clouds[b][:1], m - len(clouds[b]), axis=0)]) for b in big]))
    first = [starts[b] % len(clouds[b]) for b in big]
    idx = torch.from_numpy(farthest_point_indices(pts.numpy(), count, first))
    out[big] = torch.gather(pts, 1, idx[..., None].expand(-1, -1, 3)).numpy()


def _empty(shape, dtype: torch.dtype, shared: bool) -> torch.Tensor:
    """A new tensor, born in shared memory when ``shared``: a DataLoader worker then sends it
    without the copy (and page faults) of moving it there."""
    if not shared:
        return torch.empty(shape, dtype=dtype)
    storage = torch.empty(0, dtype=dtype)._typed_storage()._new_shared(math.prod(shape))
    return torch.empty(0, dtype=dtype).new(storage).view(shape)


def transport_fields(batch: int, points: int, gt_points: int, height: int, width: int,
                     bits: bool = True, stored_points: int = 0) -> dict:
    """{name: (shape, numpy dtype)} of the arrays of a transport batch (:func:`collate_pairs`):
    ``partial``, ``gt``, ``image``, with ``bits`` ``silhouette_bits``, and with
    ``stored_points`` > 0 ``partial_stored``."""
    fields = {"partial": ((batch, points, 3), np.float32),
              "gt": ((batch, gt_points, 3), np.float32),
              "image": ((batch, 3, height, width), np.uint8)}
    if stored_points:
        fields["partial_stored"] = ((batch, stored_points, 3), np.float32)
    if bits:
        fields["silhouette_bits"] = ((batch, 1, height, -(-width // 8)), np.uint8)
    return fields


_TORCH_DTYPES = {np.float32: torch.float32, np.uint8: torch.uint8}


def collate_pairs(pairs: list[dict], cfg: PairConfig | None = None,
                  image_dtype: str = "float32", arena=None, realism=None) -> dict:
    """Stack pairs from :func:`make_pair` into a batch (THE CONTRACT, module docstring).

    Args:
        cfg: the pairs' config (for ``fps`` reduction); default PairConfig().
        image_dtype: ``float32`` (the contract) or ``uint8`` (the transport form, ~4x smaller:
            ``image`` (B, 3, S, S) uint8 and ``silhouette_bits`` (B, 1, S, ceil(S / 8)) uint8,
            ``np.packbits`` of the silhouette along its rows); :func:`to_float` turns it into
            the contract. Inside DataLoader workers the uint8 tensors are made in shared memory
            and the small entries (K, R, t, category, model, view_*) travel by value in one
            ``_small`` entry (:class:`SmallArrays`), which :func:`to_float` unpacks.
        arena: a :class:`vipcdata.streaming.transport.SlotArena`: inside a worker, ``uint8`` batches go
            into one of its slots when one is free and large enough (``_slot`` entry instead
            of the tensors; :func:`to_float` reads it with ``arena``).
        realism: a :class:`vipcdata.streaming.realism.PairRealism`: it composites each pair's
            uint8 image and its transforms change it, and the cameras; the silhouettes stay
            the stored ones unless it replaces them.
    """
    cfg = cfg or PairConfig()
    B = len(pairs)
    worker = torch.utils.data.get_worker_info()
    shared = image_dtype == "uint8" and worker is not None
    starts = [q["fps_start"] for q in pairs]
    fps_gt = bool(cfg.gt_points) and cfg.sampling == "fps"
    sizes = {len(q["gt"]) if q["gt_index"] is None else len(q["gt_index"]) for q in pairs}
    if not fps_gt and len(sizes) != 1:
        raise SampleError(f"GT sizes differ within a batch ({sorted(sizes)}); set "
                          f"PairConfig.gt_points")
    h = w = pairs[0]["image_size"]
    fields = transport_fields(B, cfg.points, cfg.gt_points if fps_gt else sizes.pop(), h, w,
                              bits=image_dtype == "uint8", stored_points=cfg.stored_partial_points)
    # Unpacked when needed: the float contract's silhouettes, or the realism's masks.
    sils = _silhouettes(pairs, w) if realism is not None or image_dtype != "uint8" else None
    if realism is not None:
        realism.begin(sils)
    slot = arena.write(worker.id, fields) if arena is not None and shared else None
    if slot is not None:
        ref, out = slot
        batch = {"_slot": ref}
    else:
        batch = {name: _empty(shape, _TORCH_DTYPES[dtype], shared)
                 for name, (shape, dtype) in fields.items()}
        out = {name: t.numpy() for name, t in batch.items()}
    try:
        mean, scale = _fill(pairs, cfg, fps_gt, starts, out, realism, sils)
    except BaseException:
        if slot is not None:
            arena.release(ref)
        raise
    if image_dtype != "uint8":
        batch["silhouette"] = torch.from_numpy(np.stack(sils)[:, None])
    # The image view's camera in the normalised frame of the clouds.
    cams = [camera_in_frame(q["R_world"], q["t_world"], q["rotation"], m.astype(np.float64),
                            float(sc)) for q, m, sc in zip(pairs, mean, scale)]
    small = {
        "K": np.stack([q["K"] for q in pairs]).astype(np.float32),
        "R": np.stack([c[0] for c in cams]).astype(np.float32),
        "t": np.stack([c[1] for c in cams]).astype(np.float32),
        "category": [q["category"] for q in pairs], "model": [q["model"] for q in pairs],
        "view_partial": np.array([q["view_partial"] for q in pairs], dtype=np.int64),
        "view_image": np.array([q["view_image"] for q in pairs], dtype=np.int64),
    }
    if cfg.stored_partial_points:
        small["partial_stored_points"] = np.array([len(q["partial_stored"]) for q in pairs], dtype=np.int64)
    if realism is not None:
        realism.finish(small)
    if shared:  # by value in the worker's message: no shared memory segment each
        batch["_small"] = SmallArrays(small)
    else:
        batch.update({k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
                      for k, v in small.items()})
    return to_float(batch) if image_dtype == "float32" else batch


def _silhouettes(pairs: list[dict], width: int) -> list[np.ndarray]:
    """The pairs' silhouettes, unpacked: (S, S) uint8 {0, 1} each (a list: one fresh (B, S, S)
    array would cost its page faults every batch)."""
    return [q["silhouette"] if q.get("silhouette") is not None
            else np.unpackbits(q["silhouette_bits"], axis=-1, count=width) for q in pairs]


def _fill(pairs: list[dict], cfg: PairConfig, fps_gt: bool, starts, out: dict, realism=None,
          sils: list | None = None):
    """Write the batch's clouds, image planes and packed silhouettes (when ``out`` has
    ``silhouette_bits``) into ``out``, each image through ``realism`` (with the silhouettes
    ``sils``, (S, S) uint8 each, which it may replace) when given; return the GT means (B, 3)
    and scales (B,)."""
    parts, gts, mean, scale, stored = normalise(pairs)
    _stack_points(parts, cfg.points, cfg.sampling == "fps", starts, out["partial"])
    _stack_points(gts, cfg.gt_points, fps_gt, starts, out["gt"])
    if stored is not None:
        k = cfg.stored_partial_points
        tiled = [c if (idx := stored_partial_indices(len(c), k)) is None else c[idx] for c in stored]
        _stack_points(tiled, k, True, [0] * len(tiled), out["partial_stored"])
    for b, q in enumerate(pairs):
        if realism is None:
            composite(q["image"], cfg.background, out["image"][b], at=q["image_at"])
        else:  # composited by it: changed while in cache, mostly in the same pass
            realism.paint(b, out["image"][b], sils, q["image"], q["image_at"], cfg.background,
                          q["silhouette_bits"] if q.get("silhouette") is None else None)
    bits = out.get("silhouette_bits")
    if bits is not None:
        new = realism is not None and realism.replaces_silhouettes
        for b, q in enumerate(pairs):
            if not new and q.get("silhouette_bits") is not None:
                bits[b, 0] = q["silhouette_bits"]
            else:
                bits[b, 0] = np.packbits(sils[b] if new else q["silhouette"], axis=-1)
    return mean, scale


class SmallArrays:
    """The small entries of a transport batch (cameras, views, names), pickled by value: as
    tensors each would cost a shared memory segment and a file descriptor handed over a socket
    per batch (more than the bytes themselves). :func:`to_float` turns them into tensors."""

    __slots__ = ("arrays",)

    def __init__(self, arrays: dict):
        self.arrays = arrays

    def __getstate__(self):
        return self.arrays

    def __setstate__(self, state):
        self.arrays = state


def to_float(batch: dict, device=None, non_blocking: bool = False, arena=None) -> dict:
    """A batch with uint8 ``image`` and ``silhouette`` or ``silhouette_bits`` -> the contract
    (float32, image / 255, silhouette in {0, 1}), optionally moving every tensor to ``device``
    first (convert on the GPU: 4x less to copy). A batch left in a slot of ``arena``
    (``_slot``, see :func:`collate_pairs`) is read out into new tensors and its slot freed."""
    batch = dict(batch)
    ref, small = batch.pop("_slot", None), batch.pop("_small", None)
    if ref is not None and arena is None:
        raise ValueError("this batch is in a SlotArena slot: pass the arena to to_float")
    cuda = device is not None and torch.device(device).type == "cuda"
    pinned = True
    try:
        if ref is not None:
            for k, a in arena.arrays(ref).items():
                # uint8 fields become new tensors below; the rest is copied out (by numpy:
                # torch's threaded copy spins against the busy workers), for a GPU into pinned
                # memory, whence the copy to the device is asynchronous.
                keep = a.dtype == np.uint8 and device is None
                if cuda:
                    batch[k] = _pinned_copy(a)
                    pinned = pinned and batch[k].is_pinned()
                else:
                    batch[k] = torch.from_numpy(a if keep else a.copy())
        if small is not None:  # the transport form of a DataLoader worker (collate_pairs)
            batch.update({k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v
                          for k, v in small.arrays.items()})
        # A slot is reused once freed: no asynchronous copies out of it (only out of the
        # pinned copies, which the caching host allocator keeps until their copies are done).
        return _to_contract(batch, device, non_blocking and (ref is None or (cuda and pinned)))
    finally:
        if ref is not None:
            arena.release(ref)


def _pinned_copy(a: np.ndarray) -> torch.Tensor:
    """A copy of ``a`` in page-locked host memory (a plain copy where none can be had)."""
    try:
        t = torch.empty(a.shape, dtype=torch.from_numpy(np.empty(0, a.dtype)).dtype, pin_memory=True)
    except RuntimeError:
        return torch.from_numpy(a.copy())
    t.numpy()[...] = a
    return t


def _to_contract(batch: dict, device, non_blocking: bool) -> dict:
    out = {}
    for k, v in batch.items():
        if k == "silhouette_bits":
            width = batch["image"].shape[-1]
            v = torch.from_numpy(np.unpackbits(v.numpy(), axis=-1, count=width))
            k = "silhouette"
        if isinstance(v, torch.Tensor) and device is not None:
            v = v.to(device, non_blocking=non_blocking)
        if k in ("image", "silhouette") and v.dtype == torch.uint8:
            v = uint8_to_float(v, k == "image")
        out[k] = v
    return out


def uint8_to_float(a: torch.Tensor, scale: bool = True, block: int = 1 << 17) -> torch.Tensor:
    """(...) uint8 -> new (...) float32, ``a / 255`` (``scale``; bit-identical to ToTensor's)
    or ``a``. On CPU: cast, then divide in place, ``block`` elements at a time so each block is
    still in cache for the division (~1.4x numpy's one-pass cast-and-divide), in numpy, not
    torch (its intra-op threads spin against the loader's workers) nor cv2.LUT (its thread
    pool makes every later fork of the process hang)."""
    if a.device.type != "cpu":
        out = a.float()
        return out.div_(255.0) if scale else out
    out = np.empty(a.shape, np.float32)
    src, dst = a.numpy().reshape(-1), out.reshape(-1)
    for start in range(0, src.size, block):
        d = dst[start:start + block]
        np.copyto(d, src[start:start + block])
        if scale:
            np.divide(d, np.float32(255.0), out=d)
    return torch.from_numpy(out)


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
