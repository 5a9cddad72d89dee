"""Training losses of XMFnet (paper eqs. 5-8) and the silhouette edge weighting.

All point losses take pred (B, N, 3) and target (B, M, 3) float clouds and return a
scalar averaged over the batch. ``d(a, S)`` is the Euclidean distance from a to its
nearest point in S. Half-precision inputs are computed in float32.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .ops import nearest_neighbours, safe_sqrt


def chamfer_l1(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L1 Chamfer distance, paper eq. 5 (the supervised loss).

        CD_L1 = 1/2 ( 1/|P| sum_{p in P} d(p, T) + 1/|T| sum_{t in T} d(t, P) )

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float.
    Returns:
        () float.
    """
    return weighted_chamfer(pred, target, beta=0.5)


def weighted_chamfer(pred: torch.Tensor, target: torch.Tensor, beta: float = 0.25) -> torch.Tensor:
    """Weighted L1 Chamfer, paper eq. 7 (the weakly supervised L_PC).

        WCD = beta / |P| sum_{p in P} d(p, T) + (1 - beta) / |T| sum_{t in T} d(t, P)

    beta weighs pred -> target (precision), 1 - beta target -> pred (coverage); beta = 0.5
    gives :func:`chamfer_l1`. With a partial pseudo-GT, a small beta avoids penalising
    predicted points where the pseudo-GT has no points.

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float, beta in [0, 1].
    Returns:
        () float.
    """
    nn = nearest_neighbours(pred, target)
    per_cloud = beta * safe_sqrt(nn.dist_xy).mean(1) + (1.0 - beta) * safe_sqrt(nn.dist_yx).mean(1)
    return per_cloud.mean()


def density_aware_chamfer(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = 40.0, squared: bool = False
) -> torch.Tensor:
    """Density-aware Chamfer distance (DCD, Wu et al. 2021), the weakly supervised L_I term.

        DCD = 1/2 ( 1/|P| sum_{p in P} (1 - exp(-alpha d(p, T)) / n_T(t_p))
                  + 1/|T| sum_{t in T} (1 - exp(-alpha d(t, P)) / n_P(p_t)) )

    where t_p is the nearest neighbour of p in T and n_T(t_p) is the number of points of
    P whose nearest neighbour in T is t_p (its query count, >= 1), symmetrically for
    n_P. The counts are constants (no gradient). ``squared=True`` uses d^2 inside the
    exponential, as the DCD authors' code does; the default follows their paper.
    The result lies in [0, 1); 0 needs matching points with one-to-one neighbours.

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float.
        alpha: temperature of the exponential.
        squared: use squared instead of Euclidean distances.
    Returns:
        () float.
    """
    nn = nearest_neighbours(pred, target)
    d_pt = nn.dist_xy if squared else safe_sqrt(nn.dist_xy)
    d_tp = nn.dist_yx if squared else safe_sqrt(nn.dist_yx)
    n_t = _query_counts(nn.idx_xy, target.shape[1]).gather(1, nn.idx_xy)  # (B, N)
    n_p = _query_counts(nn.idx_yx, pred.shape[1]).gather(1, nn.idx_yx)  # (B, M)
    term_p = (1.0 - torch.exp(-alpha * d_pt) / n_t).mean(1)
    term_t = (1.0 - torch.exp(-alpha * d_tp) / n_p).mean(1)
    return (0.5 * (term_p + term_t)).mean()


def _query_counts(idx: torch.Tensor, size: int) -> torch.Tensor:
    """How often each of ``size`` points is someone's nearest neighbour.

    Args:
        idx: (B, Q) int64 nearest-neighbour indices in [0, size).
    Returns:
        (B, size) float counts.
    """
    counts = torch.zeros(idx.shape[0], size, dtype=torch.float32, device=idx.device)
    return counts.scatter_add_(1, idx, torch.ones_like(idx, dtype=torch.float32))


def log_kernel(sigma: float) -> torch.Tensor:
    """Laplacian-of-Gaussian kernel, zero-sum, side 2 ceil(3 sigma) + 1.

    LoG(x, y) is proportional to (x^2 + y^2 - 2 sigma^2) exp(-(x^2 + y^2) / (2 sigma^2)); the
    mean is subtracted so flat regions respond exactly 0.

    Returns:
        (S, S) float32.
    """
    half = int(math.ceil(3.0 * sigma))
    r = torch.arange(-half, half + 1, dtype=torch.float64)
    yy, xx = torch.meshgrid(r, r, indexing="ij")
    rr = (xx * xx + yy * yy) / (2.0 * sigma * sigma)
    k = (rr - 1.0) * torch.exp(-rr)
    return (k - k.mean()).float()


def silhouette_edge_band(silhouette: torch.Tensor, sigma: float = 1.0, band: int = 2) -> torch.Tensor:
    """Edge band of binary silhouettes from a Laplacian-of-Gaussian detector.

    Edges are the zero crossings of LoG(silhouette): 4-neighbours of opposite sign, or
    opposite-sign pixels on both sides of a zero pixel (values below 1e-4 of the image's
    largest |LoG| count as zero, which removes rounding noise on flat regions). A crossing
    counts only if its LoG jump exceeds 10% of the largest |LoG| (drops the kernel's weak
    side lobes); the pixels on both sides are marked. The band is every pixel within
    ``band`` pixels (Chebyshev distance) of an edge pixel: for a straight contour, a band
    2 band + 2 pixels wide centred on it.

    Args:
        silhouette: (B, 1, H, W) or (B, H, W) float, binary (values >= 0.5 are inside).
        sigma: LoG sigma in pixels.
        band: dilation half-width in pixels.

    Returns:
        (B, H, W) bool.
    """
    s = silhouette if silhouette.dim() == 4 else silhouette.unsqueeze(1)
    s = (s >= 0.5).float()
    k = log_kernel(sigma).to(s.device)
    half = k.shape[-1] // 2
    lap = F.conv2d(F.pad(s, (half,) * 4, mode="replicate"), k.view(1, 1, *k.shape))[:, 0]  # (B, H, W)
    scale = lap.abs().amax(dim=(1, 2), keepdim=True)
    sign = torch.sign(lap) * (lap.abs() > 1e-4 * scale)
    jump = 0.1 * scale
    edge = torch.zeros_like(lap, dtype=torch.bool)
    for dim in (1, 2):  # vertical, then horizontal neighbours
        n = lap.shape[dim]
        if n < 2:
            continue
        a, b = sign.narrow(dim, 0, n - 1), sign.narrow(dim, 1, n - 1)
        cross = (a * b < 0) & ((lap.narrow(dim, 0, n - 1) - lap.narrow(dim, 1, n - 1)).abs() > jump)
        edge.narrow(dim, 0, n - 1).logical_or_(cross)
        edge.narrow(dim, 1, n - 1).logical_or_(cross)
        if n < 3:
            continue
        a, mid, b = sign.narrow(dim, 0, n - 2), sign.narrow(dim, 1, n - 2), sign.narrow(dim, 2, n - 2)
        cross = (a * b < 0) & (mid == 0) & ((lap.narrow(dim, 0, n - 2) - lap.narrow(dim, 2, n - 2)).abs() > jump)
        edge.narrow(dim, 1, n - 2).logical_or_(cross)
    if band > 0:
        edge = F.max_pool2d(edge.float().unsqueeze(1), 2 * band + 1, stride=1, padding=band)[:, 0] > 0
    return edge


def rendering_loss(
    rendered: torch.Tensor,
    silhouette: torch.Tensor,
    eps: float = 0.4,
    sigma: float = 1.0,
    band: int = 2,
) -> torch.Tensor:
    """Edge-weighted L1 silhouette loss, paper eq. 8: || M . (R(Y) - S(I)) ||_1.

    S(I) is the silhouette binarised at 0.5; M = eps on the LoG edge band
    (:func:`silhouette_edge_band`) and 1 elsewhere, so slightly misplaced contours
    cost less. The norm is averaged over pixels and batch (resolution-independent);
    the weight lambda is applied by the caller.

    Args:
        rendered: (B, H, W) float in [0, 1].
        silhouette: (B, 1, H, W) or (B, H, W) float, same H, W.
        eps: weight inside the edge band.
        sigma, band: see :func:`silhouette_edge_band`.
    Returns:
        () float.
    """
    target = silhouette if silhouette.dim() == 3 else silhouette[:, 0]
    if target.shape != rendered.shape:
        raise ValueError(f"rendered {tuple(rendered.shape)} and silhouette {tuple(target.shape)} differ")
    target = (target >= 0.5).to(rendered.dtype)
    weight = torch.where(silhouette_edge_band(target, sigma, band), eps, 1.0).to(rendered.dtype)
    return (weight * (rendered - target).abs()).mean()
