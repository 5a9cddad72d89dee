"""Differentiable soft-silhouette point renderer.

Camera convention (OpenCV): world -> camera is ``X_c = R X + t``; camera axes x right,
y down, z forward (into the scene); pixels are ``(u, v) = (fx X_c/Z_c + cx, fy Y_c/Z_c + cy)``
(the full K is applied, skew included), and the *centre* of the pixel in column i, row j
is at ``(u, v) = (i, j)``. So the image spans u in [-0.5, W - 0.5].

Splat size ("normalised image units"): image coordinates are normalised so that the
shorter image side spans [-1, 1] (the PyTorch3D NDC convention); a radius r in those
units is ``r * min(H, W) / 2`` pixels. The paper's r = 0.025 at 224 x 224 is 2.8 pixels.
The radius is in screen space: it does not shrink with depth.

Each point contributes, to every pixel centre p within its radius, an opacity

    alpha(p) = (1 - |p - uv|^2 / r_px^2)^2        (0 outside the disk)

which is 1 at the centre and falls to 0 at the rim with zero slope (C1, so gradients
are continuous in the point position); ``profile="linear"`` uses ``1 - |p - uv|^2 / r_px^2``,
PyTorch3D's point weights. Pixels composite as ``value * (1 - prod_i (1 - alpha_i))``, over
every point that covers the pixel or, with ``points_per_pixel=K``, over the K nearest in depth
(PyTorch3D's rasteriser keeps K per pixel; its alpha compositing of points that all carry the
feature ``value`` gives exactly this; the authors' code renders with K = 16, value 0.8);
evaluated as ``1 - exp(sum_i log(1 - alpha_i))`` with one ``scatter_add`` over a window
of pixels around every point: no loop over points or pixels, and the work is
O(B N r_px^2), independent of the image size (plus two sorts of the (point, pixel) pairs
for ``points_per_pixel``).
"""

from __future__ import annotations

import functools
import math

import torch

DEFAULT_RADIUS = 0.025
# alpha is capped just below 1 so log(1 - alpha) stays finite at a splat centre.
_MAX_ALPHA = 1.0 - 1e-4


def radius_in_pixels(radius: float, image_size: tuple[int, int]) -> float:
    """Splat radius in pixels for a radius in normalised units (shorter side = 2 units)."""
    return radius * min(image_size) / 2.0


def project_points(
    points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole projection, OpenCV convention.

    Args:
        points: (B, N, 3) float, world frame.
        K: (B, 3, 3) float intrinsics.
        R: (B, 3, 3) float world -> camera rotation.
        t: (B, 3) float world -> camera translation.

    Returns:
        uv: (B, N, 2) float pixel coordinates (pixel (i, j) centred at (i, j)); undefined
            (but finite) for points with depth <= 0.
        depth: (B, N) float camera-frame Z.
    """
    cam = points @ R.transpose(1, 2) + t.unsqueeze(1)
    depth = cam[..., 2]
    pix = cam @ K.transpose(1, 2)
    safe = torch.where(depth > 1e-8, pix[..., 2], torch.ones_like(depth))
    return pix[..., :2] / safe.unsqueeze(-1), depth


@functools.lru_cache(maxsize=64)
def _window_offsets(r_px: float, device: torch.device) -> torch.Tensor:
    """Integer pixel offsets that can lie within r_px of a point whose nearest pixel centre is the origin.

    The nearest centre is at most sqrt(0.5) from the point, so offsets up to r_px + sqrt(0.5)
    cover the disk; corners further out can never receive alpha > 0.

    Returns:
        (P, 2) int64 (du, dv).
    """
    w = int(math.ceil(r_px + 0.5))
    r = torch.arange(-w, w + 1)
    du, dv = torch.meshgrid(r, r, indexing="xy")
    off = torch.stack([du.reshape(-1), dv.reshape(-1)], dim=1)
    keep = (off * off).sum(1) <= (r_px + math.sqrt(0.5)) ** 2
    # Made on the host (a boolean mask's size is read there) once per radius and device, and
    # cached: the training step then neither syncs nor copies for it. Callers must not modify it.
    return off[keep].to(device)


def render_silhouette(
    points: torch.Tensor,
    K: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    image_size: tuple[int, int] = (224, 224),
    radius: float = DEFAULT_RADIUS,
    znear: float = 1e-3,
    profile: str = "smooth",
    points_per_pixel: int = 0,
    value: float = 1.0,
) -> torch.Tensor:
    """Soft silhouette of a batch of point clouds (see the module docstring).

    Args:
        points: (B, N, 3) float, world frame.
        K: (B, 3, 3) float intrinsics for an image of ``image_size``.
        R: (B, 3, 3) float, t: (B, 3) float world -> camera.
        image_size: (H, W) in pixels.
        radius: splat radius in normalised units (shorter side spans [-1, 1]).
        znear: points with camera depth <= znear are not drawn.
        profile: "smooth" ((1 - d^2 / r^2)^2) or "linear" (1 - d^2 / r^2, PyTorch3D's).
        points_per_pixel: composite only the K nearest covering points in depth (0: all).
        value: the silhouette's value where fully covered (PyTorch3D: the points' feature).

    Returns:
        (B, H, W) float in [0, value], differentiable w.r.t. ``points`` (and the camera).
        Computed in float32 (float64 inputs stay float64), autocast disabled.
    """
    if profile not in ("smooth", "linear"):
        raise ValueError(f"profile must be 'smooth' or 'linear', got {profile!r}")
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"expected (B, N, 3) points, got {tuple(points.shape)}")
    H, W = int(image_size[0]), int(image_size[1])
    B, N, _ = points.shape
    device = points.device
    with torch.autocast(device.type, enabled=False):
        dtype = torch.float64 if points.dtype == torch.float64 else torch.float32
        uv, depth = project_points(points.to(dtype), K.to(dtype), R.to(dtype), t.to(dtype))
        r_px = radius_in_pixels(radius, (H, W))
        off = _window_offsets(r_px, device)  # (P, 2)

        # Window positions come from the detached, rounded centre; alpha depends on the
        # exact centre, so gradients flow through uv only.
        uv_clamped = torch.nan_to_num(uv.detach(), nan=-1e6).clamp(-1e6, 1e6)
        centre = torch.round(uv_clamped).long()  # (B, N, 2)
        pix = centre.unsqueeze(2) + off  # (B, N, P, 2)
        d2 = ((pix.to(dtype) - uv.unsqueeze(2)) ** 2).sum(-1)  # (B, N, P)
        s = (1.0 - d2 / (r_px * r_px)).clamp_min(0.0)
        alpha = (s * s if profile == "smooth" else s).clamp_max(_MAX_ALPHA)
        px, py = pix[..., 0], pix[..., 1]
        valid = (px >= 0) & (px < W) & (py >= 0) & (py < H) & (depth > znear).unsqueeze(-1)
        batch = torch.arange(B, device=device).view(B, 1, 1)
        flat = torch.where(valid, (batch * H + py) * W + px, torch.zeros_like(px))
        if points_per_pixel > 0:
            valid = valid & _nearest_in_depth(flat, valid & (d2 < r_px * r_px), depth.detach(), points_per_pixel)
        log_t = torch.where(valid, torch.log1p(-alpha), torch.zeros_like(alpha))
        acc = torch.zeros(B * H * W, dtype=dtype, device=device).scatter_add(0, flat.reshape(-1), log_t.reshape(-1))
        return -value * torch.expm1(acc).view(B, H, W)


@torch.no_grad()
def _nearest_in_depth(flat: torch.Tensor, covers: torch.Tensor, depth: torch.Tensor, k: int) -> torch.Tensor:
    """Which (point, pixel) pairs are among the k nearest in depth of the points covering
    their pixel.

    Args:
        flat: (B, N, P) int64 pixel index of each pair; covers: (B, N, P) bool, the pair's
            point covers that pixel; depth: (B, N) camera depth of the points.
    Returns:
        (B, N, P) bool.
    """
    big = flat.numel() + 1
    key_pix = torch.where(covers, flat, torch.full_like(flat, big)).reshape(-1)
    key_depth = depth.unsqueeze(-1).expand_as(flat).reshape(-1)
    order = torch.sort(key_depth, stable=True).indices  # by depth, then (stably) by pixel
    order = order[torch.sort(key_pix[order], stable=True).indices]
    pix_sorted = key_pix[order]
    pos = torch.arange(pix_sorted.numel(), device=flat.device)
    starts = torch.ones_like(pix_sorted, dtype=torch.bool)
    starts[1:] = pix_sorted[1:] != pix_sorted[:-1]
    first = torch.cummax(torch.where(starts, pos, torch.zeros_like(pos)), 0).values
    keep_sorted = (pos - first < k) & (pix_sorted != big)
    keep = torch.zeros_like(keep_sorted)
    keep[order] = keep_sorted
    return keep.view_as(flat)
