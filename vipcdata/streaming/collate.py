"""Batches of training pairs: the frame move and normalisation of a batch, its clouds brought to
their point counts, its images composited, and its cameras in the clouds' frame.

Batches are dicts (THE CONTRACT, docs/FORMAT.md "Loader batches"): ``partial`` (B, N, 3) float32,
``gt`` (B, P, 3) float32 (P = 2048 for the default trees, 3,500 for the public release),
``image`` (B, 3, S, S) float32 in [0, 1], ``silhouette`` (B, 1, S, S) float32 in {0, 1}, ``K``
(B, 3, 3), ``R`` (B, 3, 3), ``t`` (B, 3) float32, ``category`` list[str] (synset ids), ``model``
list[str], ``view_partial`` (B,) int64, ``view_image`` (B,) int64; with
``PairConfig.stored_partial_points`` K > 0 also ``partial_stored`` (B, K, 3) float32 and
``partial_stored_points`` (B,) int64 (how many points each had as stored).

Between processes a batch travels in its transport form (uint8 images, packed silhouettes,
:func:`transport_fields`), which :func:`vipcdata.streaming.contract.to_float` turns into the
contract.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from ..cameras import camera_in_frame
from ..geometry import farthest_point_indices
from ..images import composite
from ..storage.errors import SampleError
from .contract import to_float
from .pairs import PairConfig, stored_partial_indices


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
    # cv2.transform (SIMD; numpy's matmul over (N, 3) x (3, 3) runs a scalar loop).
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
