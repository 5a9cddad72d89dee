"""Synthetic batches of the trainer's data contract, made from random ellipsoids: for the tests
and for step timings without data (``xmfnet.run.build``'s ``batches``; ``tools/gpu/check.py``).

Each field is what the loaders give (``vipcdata.streaming.contract``): partial and GT clouds, an
image, its exact silhouette and the camera that sees it.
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
