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

from ..geometry import farthest_point_indices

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
        idx = torch.from_numpy(farthest_point_indices(cand.detach().cpu().numpy(), count,
                                                      start.numpy(), valid.numpy()))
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


def _rotation_xyz(angles: torch.Tensor) -> torch.Tensor:
    """(B, 3) angles -> (B, 3, 3) Rx(a) @ Ry(b) @ Rz(c)."""
    c, s = angles.cos(), angles.sin()
    one, zero = torch.ones_like(c[:, 0]), torch.zeros_like(c[:, 0])
    rx = torch.stack([one, zero, zero, zero, c[:, 0], -s[:, 0], zero, s[:, 0], c[:, 0]], 1).view(-1, 3, 3)
    ry = torch.stack([c[:, 1], zero, s[:, 1], zero, one, zero, -s[:, 1], zero, c[:, 1]], 1).view(-1, 3, 3)
    rz = torch.stack([c[:, 2], -s[:, 2], zero, s[:, 2], c[:, 2], zero, zero, zero, one], 1).view(-1, 3, 3)
    return rx @ ry @ rz


@dataclass(frozen=True)
class RangeImageResample:
    """The authors' code's resampling: a planar range image of the partial from a random pose,
    back-projected to new points (their C++/PCL ``randpartial``, made seeded and batched).

    Per cloud: a sensor rotated by Rx(a) Ry(b) Rz(c), a, b, c ~ U[0, 2 pi), placed at unit
    distance from the origin looking at it (position -R e_z, viewing along R e_z); a
    ``width`` x ``height`` image with focal length ``focal`` (pixels) and the principal point at
    the image centre. Each point in front of the sensor lands on its nearest pixel, which keeps
    the smallest range of the points landing there; a pixel no point lands on takes the
    smallest range of the points whose 2 x 2 pixel neighbourhood (floor / ceil of the exact
    image position) covers it (PCL's z-buffer of ``RangeImagePlanar``). Every pixel with a
    range becomes a point on its pixel centre's ray at that range; ``points`` of them are kept
    in a random order, repeated at random when there are fewer. At this resolution (about a
    thousandth of the unit sphere per pixel) few points hide others: the result is mostly the
    partial itself, quantised to the pixel grid, slightly thickened by the neighbour fill.

    ``resample(partial (B, N, 3), generator) -> (input (B, points, 3), pseudo_gt = partial)``.
    """

    width: int = 1600
    height: int = 1200
    focal: float = 1000.0
    points: int = 2048

    def __call__(self, partial: torch.Tensor, generator: torch.Generator):
        pts = partial.detach().cpu().to(torch.float64)
        B = pts.shape[0]
        R = _rotation_xyz(torch.rand(B, 3, generator=generator, dtype=torch.float64) * (2 * np.pi))
        world, cloud = self.range_image_points(pts, R, -R[:, :, 2])  # sensor at -R e_z: unit distance
        out = torch.empty(B, self.points, 3, dtype=torch.float64)
        for b in range(B):  # per cloud: a random order of its pixels, cycled or cut to `points`
            mine = world[cloud == b]
            if len(mine) == 0:
                raise ValueError(f"cloud {b} has no point in front of the sensor")
            order = torch.randperm(len(mine), generator=generator)
            if len(mine) < self.points:
                extra = torch.randint(len(mine), (self.points - len(mine),), generator=generator)
                order = torch.cat([order, extra])
            out[b] = mine[order[: self.points]]
        return out.to(partial.device, partial.dtype), partial.clone()

    def range_image_points(self, pts: torch.Tensor, R: torch.Tensor, t: torch.Tensor):
        """The back-projected range image of every cloud from a given sensor pose.

        Args:
            pts: (B, N, 3) float64; R: (B, 3, 3) sensor -> world rotation; t: (B, 3) the
                sensor's position (sensor -> world: p = R q + t; the sensor looks along +z).
        Returns:
            points: (M, 3) float64, one per pixel with a range, clouds one after another;
            cloud: (M,) int64, the cloud each comes from.
        """
        B = pts.shape[0]
        cam = (pts - t[:, None]) @ R  # R^T (p - t)
        W, H, f = self.width, self.height, float(self.focal)
        cx, cy = W / 2.0, H / 2.0
        z = cam[..., 2]
        front = z > 0
        zs = torch.where(front, z, torch.ones_like(z))
        xr, yr = cx + f * cam[..., 0] / zs, cy + f * cam[..., 1] / zs
        rng = cam.norm(dim=-1)
        base = (torch.arange(B) * (W * H))[:, None]

        def pixel_ids(x, y, ok):  # (B, N) int64 -> flat ids, -1 where not usable
            inside = ok & (x >= 0) & (x < W) & (y >= 0) & (y < H)
            return torch.where(inside, base + y * W + x, torch.full_like(x, -1))

        x, y = torch.round(xr).long(), torch.round(yr).long()
        direct = pixel_ids(x, y, front)
        fx, cx_ = torch.floor(xr).long(), torch.ceil(xr).long()
        fy, cy_ = torch.floor(yr).long(), torch.ceil(yr).long()
        around = torch.stack([pixel_ids(nx, ny, front & ~((nx == x) & (ny == y)) & (direct >= 0))
                              for nx, ny in ((fx, fy), (fx, cy_), (cx_, fy), (cx_, cy_))], -1)

        def smallest(ids, ranges):  # unique pixel ids and the smallest range landing on each
            keep = ids >= 0
            uniq, inv = torch.unique(ids[keep], return_inverse=True)
            best = torch.full((len(uniq),), float("inf"), dtype=ranges.dtype)
            return uniq, best.scatter_reduce(0, inv, ranges[keep], "amin")

        d_ids, d_rng = smallest(direct, rng)
        n_ids, n_rng = smallest(around, rng[..., None].expand_as(around))
        filled = ~torch.isin(n_ids, d_ids)
        ids = torch.cat([d_ids, n_ids[filled]])
        ranges = torch.cat([d_rng, n_rng[filled]])
        cloud, local = ids // (W * H), ids % (W * H)
        i, j = (local // W).to(torch.float64), (local % W).to(torch.float64)
        zc = f * ranges / torch.sqrt((cy - i) ** 2 + (cx - j) ** 2 + f * f)
        back = torch.stack([(j - cx) * zc / f, (i - cy) * zc / f, zc], -1)  # camera frame
        return (R[cloud] @ back[..., None])[..., 0] + t[cloud], cloud

    batch = Resample.batch  # the same batch-dict form (a stream transform)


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
            order = torch.from_numpy(farthest_point_indices(pts.detach().cpu().numpy(), N,
                                                            start.numpy()))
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
