"""Augmentations of the weakly supervised setting: resampling and symmetric mixup (batched torch).

* :class:`Resample` removes an occlusion-like part of each partial: the points hidden from a random
  viewpoint (a z-buffer over the points, ``viewpoint``) or a random half-space (``halfspace``),
  and resamples what is left back to N points. The original partial becomes the pseudo ground
  truth. ``resample(partial, generator) -> (input, pseudo_gt)``, both (B, N, 3).
* :class:`Mixup` pairs every sample with another of the batch, draws lambda ~ Beta(a, a) (or
  U[low, high], the reference's U[0.4, 0.6]), takes round(lambda N) points of the first and
  N - round(lambda N) of the second (random or FPS subsets), blends the images with the same
  lambda and unites the silhouettes. ``mixup(batch, generator) -> batch``.

Both take a ``torch.Generator`` and are deterministic given its state. On batches, call them
directly; inside the streaming pipeline pass them as ``StreamConfig(transforms=(resample.batch,
mixup))`` (run in the DataLoader workers, seeded per batch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .pairs import farthest_point_indices

POINT_KEYS = ("partial", "gt", "pseudo_gt")


def _random_directions(batch: int, generator: torch.Generator, dtype) -> torch.Tensor:
    d = torch.randn(batch, 3, generator=generator, dtype=dtype)
    return d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _resample_kept(points: torch.Tensor, order: torch.Tensor, kept: torch.Tensor, count: int,
                   method: str, generator: torch.Generator) -> torch.Tensor:
    """(B, count, 3) from the first ``kept[b]`` points of ``order[b]`` (random or FPS)."""
    B, M, _ = points.shape
    pos = torch.arange(M).expand(B, M)
    valid = pos < kept[:, None]
    if method == "fps":
        cand = torch.gather(points, 1, order[..., None].expand(-1, -1, 3))
        start = (torch.rand(B, generator=generator) * kept).long()
        idx = farthest_point_indices(cand, count, start, valid)
        return torch.gather(cand, 1, idx[..., None].expand(-1, -1, 3))
    # Kept points in random order first, then cycled: each is used floor or ceil(N / kept) times.
    keys = torch.rand(B, M, generator=generator) + (~valid).to(points.dtype) * 2.0
    perm = keys.argsort(dim=1)
    slot = torch.arange(count)[None] % kept[:, None]
    src = torch.gather(order, 1, torch.gather(perm, 1, slot))
    return torch.gather(points, 1, src[..., None].expand(-1, -1, 3))


@dataclass(frozen=True)
class Resample:
    """Further-partialise a batch of partial clouds.

    Attributes:
        method: ``viewpoint`` (keep the points seen from a random direction: a z-buffer of
            ``grid`` x ``grid`` cells over the cloud's projection, each point splatted on 3 x 3
            cells; a point is hidden when it is more than ``depth_tolerance`` footprints (3
            cells, in world units at its depth) behind the nearest point covering its cell),
            ``halfspace`` (keep the points below a random plane), or ``mixed`` (each sample
            draws one of the two).
        keep: (low, high) fraction of points kept. ``halfspace`` draws it uniformly in the
            range; ``viewpoint`` keeps what is visible, clamped to the range (nearest points
            first).
        grid, depth_tolerance: the z-buffer of ``viewpoint`` (grid 0: sqrt(N) / 3, about two
            front points per cell).
        distance: camera distance of ``viewpoint``, in cloud radii from the centroid.
        sampling: ``random`` (kept points shuffled and cycled) or ``fps``.
    """

    method: str = "viewpoint"
    keep: tuple = (0.4, 0.8)
    grid: int = 0
    depth_tolerance: float = 1.0
    distance: float = 3.0
    sampling: str = "random"

    def __post_init__(self):
        if self.method not in ("viewpoint", "halfspace", "mixed"):
            raise ValueError(f"method must be viewpoint, halfspace or mixed, got {self.method!r}")
        if not 0.0 < self.keep[0] <= self.keep[1] <= 1.0:
            raise ValueError(f"keep must be 0 < low <= high <= 1, got {self.keep}")
        if self.sampling not in ("random", "fps"):
            raise ValueError("sampling must be random or fps")
        if self.grid < 0 or self.distance <= 1.0:
            raise ValueError("grid must be >= 0 and distance > 1")

    def _viewpoint_scores(self, pts, center, radius, generator):
        """Sort keys: visible points by depth, then hidden ones; and the visible counts."""
        B, N, _ = pts.shape
        d = _random_directions(B, generator, pts.dtype)  # from the centroid towards the camera
        cam = center + d[:, None] * (self.distance * radius)
        rel = pts - cam
        depth = -(rel * d[:, None]).sum(-1)  # along the viewing direction -d, positive
        # An orthonormal image basis perpendicular to d.
        helper = torch.where(d[:, :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0]),
                             torch.tensor([0.0, 1.0, 0.0])).to(pts.dtype)
        u = torch.linalg.cross(d, helper)
        u = u / u.norm(dim=1, keepdim=True)
        w = torch.linalg.cross(d, u)
        x = (rel * u[:, None]).sum(-1) / depth
        y = (rel * w[:, None]).sum(-1) / depth
        g = self.grid or max(4, round(N ** 0.5 / 3))  # ~2 front points per cell
        cells, size = [], []
        for c in (x, y):
            lo, hi = c.min(1, keepdim=True).values, c.max(1, keepdim=True).values
            size.append((hi - lo).clamp_min(1e-9) / g)
            cells.append(((c - lo) / size[-1]).long().clamp_(0, g - 1))
        cell = cells[0] * g + cells[1]
        zmin = torch.full((B, g * g), float("inf"), dtype=pts.dtype)
        # Each point covers its cell and the 8 around it, so sparse front surfaces leave no holes
        # for the points behind them to show through.
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                near = (cells[0] + dx).clamp(0, g - 1) * g + (cells[1] + dy).clamp(0, g - 1)
                zmin.scatter_reduce_(1, near, depth, reduce="amin")
        # Tolerance in footprints (3 cells at the point's depth): slanted front surfaces stay.
        tol = self.depth_tolerance * 3 * torch.maximum(size[0], size[1]) * depth
        visible = depth <= torch.gather(zmin, 1, cell) + tol
        return depth + (~visible).to(pts.dtype) * 1e6, visible.sum(1)

    def __call__(self, partial: torch.Tensor, generator: torch.Generator):
        """Args:
            partial: (B, N, 3) float.
        Returns:
            input (B, N, 3): the further-partialised cloud resampled to N points;
            pseudo_gt (B, N, 3): a copy of ``partial``.
        """
        pts = partial.detach().cpu()
        B, N, _ = pts.shape
        lo, hi = (max(1, round(f * N)) for f in self.keep)
        center = pts.mean(1, keepdim=True)
        radius = (pts - center).norm(dim=-1).max(1).values.clamp_min(1e-9)[:, None, None]
        plane = _random_directions(B, generator, pts.dtype)
        half_score = (pts * plane[:, None]).sum(-1)
        frac = torch.rand(B, generator=generator, dtype=torch.float64)
        half_kept = (lo + frac * (hi - lo)).round().long()
        view_score, view_kept = self._viewpoint_scores(pts, center, radius, generator)
        view_kept = view_kept.clamp(lo, hi)
        use_view = torch.full((B,), self.method == "viewpoint")
        if self.method == "mixed":
            use_view = torch.rand(B, generator=generator) < 0.5
        score = torch.where(use_view[:, None], view_score, half_score)
        kept = torch.where(use_view, view_kept, half_kept)
        order = score.argsort(dim=1)
        out = _resample_kept(pts, order, kept, N, self.sampling, generator)
        return out.to(partial.device, partial.dtype), partial.clone()

    def batch(self, batch: dict, generator: torch.Generator) -> dict:
        """Batch-dict form (a stream transform): ``pseudo_gt`` = the partial, ``partial`` =
        the resampled input."""
        out = dict(batch)
        out["partial"], out["pseudo_gt"] = self(batch["partial"], generator)
        return out


@dataclass(frozen=True)
class Mixup:
    """Symmetric mixup of a batch dict.

    Attributes:
        alpha: lambda ~ Beta(alpha, alpha) when ``uniform`` is None.
        uniform: (low, high): lambda ~ U[low, high] instead (the reference: (0.4, 0.6)).
        per_batch: one lambda for the whole batch (the reference) instead of one per sample.
        partner: ``shift`` (a random cyclic shift of the batch: never oneself) or
            ``permutation`` (a random permutation, as the reference: may be oneself).
        sampling: subsets of each cloud by ``random`` choice or ``fps`` (FPS prefixes).
        fps_start: ``random`` start index, or ``first`` (index 0, the reference's CUDA FPS).
        shuffle_points: permute the mixed points at random (one permutation for every key of
            the same size, as the reference), instead of own points first, partner's after.
        point_keys: cloud keys mixed when present (each with its own N).
    Adds ``mix_lambda`` (B,) float32 (the share of the sample itself) and ``mix_partner`` (B,)
    int64; cameras, ids and views stay those of the sample itself. :meth:`reference` is the
    authors' code's mixup.
    """

    alpha: float = 1.0
    uniform: tuple | None = None
    per_batch: bool = False
    partner: str = "shift"
    sampling: str = "random"
    fps_start: str = "random"
    shuffle_points: bool = False
    point_keys: tuple = POINT_KEYS

    @classmethod
    def reference(cls, **overrides) -> "Mixup":
        """The authors' code's mixup: one lambda ~ U[0.4, 0.6] per batch, partners by a random
        permutation, FPS subsets from index 0, a random point order."""
        kw = dict(uniform=(0.4, 0.6), per_batch=True, partner="permutation", sampling="fps",
                  fps_start="first", shuffle_points=True)
        return cls(**{**kw, **overrides})

    def __post_init__(self):
        if self.uniform is None and not self.alpha > 0:
            raise ValueError("alpha must be > 0")
        if self.uniform is not None and not 0.0 <= self.uniform[0] <= self.uniform[1] <= 1.0:
            raise ValueError(f"uniform must be 0 <= low <= high <= 1, got {self.uniform}")
        if self.sampling not in ("random", "fps"):
            raise ValueError("sampling must be random or fps")
        if self.partner not in ("shift", "permutation"):
            raise ValueError("partner must be shift or permutation")
        if self.fps_start not in ("random", "first"):
            raise ValueError("fps_start must be random or first")

    def draw(self, batch_size: int, generator: torch.Generator):
        """(lambda (B,) float64, partner (B,) int64): per sample or one for the batch; partners
        by a cyclic shift (never oneself) or a permutation."""
        seed = int(torch.randint(0, 2 ** 62, (1,), generator=generator))
        rng = np.random.default_rng(seed)
        n = 1 if self.per_batch else batch_size
        lam = (rng.uniform(*self.uniform, n) if self.uniform is not None else rng.beta(self.alpha, self.alpha, n))
        lam = np.broadcast_to(lam, (batch_size,)).copy()
        if self.partner == "permutation":
            partner = rng.permutation(batch_size)
        else:
            shift = int(rng.integers(1, batch_size)) if batch_size > 1 else 0
            partner = (np.arange(batch_size) + shift) % batch_size
        return torch.from_numpy(lam), torch.from_numpy(partner)

    def _mix_points(self, pts: torch.Tensor, lam: torch.Tensor, partner: torch.Tensor,
                    generator: torch.Generator) -> torch.Tensor:
        B, N, _ = pts.shape
        n_own = (lam * N).round().long()
        if self.sampling == "fps":
            start = (torch.randint(0, N, (B,), generator=generator) if self.fps_start == "random"
                     else torch.zeros(B, dtype=torch.long))
            order = farthest_point_indices(pts.detach().cpu().float(), N, start)
        else:
            order = torch.rand(B, N, generator=generator).argsort(dim=1)
        order = order.to(pts.device)
        j = torch.arange(N, device=pts.device)[None]
        own = n_own.to(pts.device)[:, None]
        take_own = j < own
        # Position j takes the j-th chosen point of the sample itself, or the (j - own)-th of the
        # partner (whose own order is used, so both subsets are random / FPS subsets).
        src_row = torch.where(take_own, torch.arange(B, device=pts.device)[:, None],
                              partner.to(pts.device)[:, None])
        src_rank = torch.where(take_own, j, j - own)
        src_idx = order[src_row, src_rank]
        return pts[src_row, src_idx]

    def __call__(self, batch: dict, generator: torch.Generator) -> dict:
        """Args:
            batch: a loader batch: at least one point key; ``image`` (B, 3, H, W) float and
                ``silhouette`` are mixed when present.
        Returns:
            the mixed batch (a new dict; the input is not modified).
        """
        keys = [k for k in self.point_keys if k in batch]
        if not keys:
            raise KeyError(f"mixup needs one of {self.point_keys} in the batch")
        lam, partner = self.draw(batch[keys[0]].shape[0], generator)
        out = dict(batch)
        shuffles: dict[int, torch.Tensor] = {}  # one point permutation per cloud size
        for key in keys:
            out[key] = self._mix_points(batch[key], lam, partner, generator)
            if self.shuffle_points:
                n = out[key].shape[1]
                if n not in shuffles:
                    shuffles[n] = torch.randperm(n, generator=generator).to(out[key].device)
                out[key] = out[key][:, shuffles[n]]
        if "image" in batch:
            img = batch["image"]
            w = lam.to(img.device, img.dtype)[:, None, None, None]
            out["image"] = w * img + (1 - w) * img[partner.to(img.device)]
        if "silhouette" in batch:
            sil = batch["silhouette"]
            out["silhouette"] = torch.maximum(sil, sil[partner.to(sil.device)])
        out["mix_lambda"] = lam.float()
        out["mix_partner"] = partner
        return out


resample = Resample()
mixup = Mixup()
