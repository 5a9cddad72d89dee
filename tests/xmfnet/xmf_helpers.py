"""Test helpers for the xmfnet tests: synthetic batches, minimal weak-mode augmentations and a
comparison of metrics logs.

These are NOT the project's augmentations (those live in vipcdata.augment); they only
honour the callable contracts the trainer expects.
"""

from __future__ import annotations

import math

import torch


def camera(batch: int, image_size: int, distance: float = 2.5, fov_deg: float = 40.0):
    """Camera on the +z axis looking at the origin (OpenCV convention): K, R, t."""
    f = 0.5 * image_size / math.tan(math.radians(fov_deg) / 2)
    c = (image_size - 1) / 2
    K = torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]]).expand(batch, 3, 3).contiguous()
    R = torch.eye(3).expand(batch, 3, 3).contiguous()
    t = torch.tensor([0.0, 0.0, distance]).expand(batch, 3).contiguous()
    return K, R, t


def ellipsoid_points(axes: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """(B, 3) semi-axes -> (B, n, 3) points on the ellipsoid surfaces."""
    d = torch.randn(axes.shape[0], n, 3, generator=generator)
    return d / d.norm(dim=-1, keepdim=True) * axes.unsqueeze(1)


def ellipsoid_silhouette(axes: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, size: int) -> torch.Tensor:
    """Exact silhouettes of origin-centred ellipsoids: pixels whose viewing ray (through the
    pixel centre) meets the surface. (B, 3) semi-axes -> (B, 1, size, size) float {0, 1}."""
    B = axes.shape[0]
    j, i = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32), indexing="ij")
    pix = torch.stack([i, j, torch.ones_like(i)], -1).view(1, -1, 3)  # (1, P, 3)
    rays_cam = pix @ torch.linalg.inv(K).transpose(1, 2)  # (B, P, 3)
    dirs = rays_cam @ R  # camera -> world: R^T d
    origin = -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)  # camera centre in world
    a = axes.unsqueeze(1)
    o, d = origin.unsqueeze(1) / a, dirs / a  # ellipsoid -> unit sphere
    qa, qb, qc = (d * d).sum(-1), 2 * (o * d).sum(-1), (o * o).sum(-1) - 1
    inside = qb * qb - 4 * qa * qc >= 0
    return inside.float().view(B, 1, size, size)


def make_batch(
    batch: int = 2,
    n_partial: int = 512,
    n_gt: int = 512,
    image_size: int = 64,
    seed: int = 0,
    categories: tuple[str, ...] = ("02691156", "03001627"),
    views: tuple[int, ...] | None = None,
) -> dict:
    """A batch following the trainer's data contract, built from random ellipsoids.

    The partial is the part of a denser sample with x > -0.1 (the rest is "occluded");
    the silhouette is the exact silhouette of the ellipsoid seen by the batch camera.
    """
    g = torch.Generator().manual_seed(seed)
    axes = 0.4 + 0.5 * torch.rand(batch, 3, generator=g)
    gt = ellipsoid_points(axes, n_gt, g)
    dense = ellipsoid_points(axes, 4 * n_partial, g)
    partial = torch.stack([d[d[:, 0] > -0.1][:n_partial] for d in dense])
    K, R, t = camera(batch, image_size)
    sil = ellipsoid_silhouette(axes, K, R, t, image_size)
    image = torch.cat([sil, 0.5 * sil, 1 - sil], dim=1)
    views = views if views is not None else tuple(range(batch))
    return {
        "partial": partial, "gt": gt, "image": image, "silhouette": sil, "K": K, "R": R, "t": t,
        "category": [categories[i % len(categories)] for i in range(batch)],
        "model": [f"obj{seed}_{i}" for i in range(batch)],
        "view_partial": torch.tensor(views, dtype=torch.long),
        "view_image": torch.tensor(views, dtype=torch.long),
    }


def simple_resample(partial: torch.Tensor, generator: torch.Generator):
    """Drop the points nearest to a random direction (about a quarter), refill to N by
    repeating random survivors. Returns (input, pseudo_gt=partial)."""
    B, N, _ = partial.shape
    direction = torch.randn(B, 1, 3, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    score = (partial * direction).sum(-1)  # (B, N)
    keep = score.argsort(dim=1)[:, : (3 * N) // 4]
    refill = torch.randint(keep.shape[1], (B, N - keep.shape[1]), generator=generator)
    idx = torch.cat([keep, keep.gather(1, refill)], dim=1)
    return partial.gather(1, idx.unsqueeze(-1).expand(-1, -1, 3)), partial


def simple_mixup(batch: dict, generator: torch.Generator) -> dict:
    """Pair sample i with i+1 (cyclic); take a share lam ~ U[0.4, 0.6] of each cloud's
    points from i and the rest from i+1, blend images with the same lam."""
    out = dict(batch)
    B = batch["partial"].shape[0]
    if B < 2:
        return out
    lam = 0.4 + 0.2 * torch.rand((), generator=generator).item()
    other = torch.roll(torch.arange(B), -1)
    for key in ("partial", "gt"):
        pts = batch[key]
        n = pts.shape[1]
        k = int(round(lam * n))
        perm = torch.randperm(n, generator=generator)
        out[key] = torch.cat([pts[:, perm[:k]], pts[other][:, perm[k:]]], dim=1)
    if "image" in batch:
        out["image"] = lam * batch["image"] + (1 - lam) * batch["image"][other]
    return out


def assert_same_epoch_means(straight: list[dict], resumed: list[dict]) -> None:
    """The epoch records' loss means (not their times) equal an uninterrupted run's."""
    def means(recs):
        return {r["epoch"]: {k: v for k, v in r.items() if k not in ("epoch_time_s", "kind")}
                for r in recs if r["kind"] == "epoch"}
    a, b = means(straight), means(resumed)
    assert a.keys() == b.keys() and a
    for epoch in a:
        assert a[epoch].keys() == b[epoch].keys(), epoch
        for k, v in a[epoch].items():
            assert math.isclose(b[epoch][k], v, rel_tol=1e-9), (epoch, k, b[epoch][k], v)
