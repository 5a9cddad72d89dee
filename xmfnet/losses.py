"""Training losses of XMFnet (paper eqs. 5-8) and the silhouette edge weighting.

All point losses take pred (B, N, 3) and target (B, M, 3) float clouds and return a
scalar averaged over the batch. ``d(a, S)`` is the Euclidean distance from a to its
nearest point in S. Half-precision inputs are computed in float32.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .metrics import FSCORE_THRESHOLD
from .ops import NearestNeighbours, nearest_neighbours, safe_sqrt


def chamfer_l1(pred: torch.Tensor, target: torch.Tensor, nn: NearestNeighbours | None = None) -> torch.Tensor:
    """L1 Chamfer distance, paper eq. 5 (the supervised loss).

        CD_L1 = 1/2 ( 1/|P| sum_{p in P} d(p, T) + 1/|T| sum_{t in T} d(t, P) )

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float.
        nn: ``nearest_neighbours(pred, target)`` when already computed (losses of one step
            share it: the sweep is most of their cost).
    Returns:
        () float.
    """
    return weighted_chamfer(pred, target, beta=0.5, nn=nn)


def weighted_chamfer(pred: torch.Tensor, target: torch.Tensor, beta: float = 0.25,
                     squared: bool = False, nn: NearestNeighbours | None = None) -> torch.Tensor:
    """Weighted Chamfer, paper eq. 7 (the weakly supervised L_PC).

        WCD = beta / |P| sum_{p in P} d(p, T) + (1 - beta) / |T| sum_{t in T} d(t, P)

    beta weighs pred -> target (precision), 1 - beta target -> pred (coverage); beta = 0.5
    gives :func:`chamfer_l1`. With a partial pseudo-GT, a small beta avoids penalising
    predicted points where the pseudo-GT has no points. ``squared`` uses d^2 (the authors'
    code: 0.75 mean d(t, P)^2 + 0.25 mean d(p, T)^2, i.e. beta = 0.25).

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float, beta in [0, 1].
        squared: squared instead of Euclidean distances.
        nn: ``nearest_neighbours(pred, target)`` when already computed.
    Returns:
        () float.
    """
    nn = nearest_neighbours(pred, target) if nn is None else nn
    d_pt, d_tp = (nn.dist_xy, nn.dist_yx) if squared else (safe_sqrt(nn.dist_xy), safe_sqrt(nn.dist_yx))
    per_cloud = beta * d_pt.mean(1) + (1.0 - beta) * d_tp.mean(1)
    return per_cloud.mean()


def density_aware_chamfer(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = 40.0, squared: bool = False,
    count_power: float = 1.0, target_weight: float = 0.5, size_factor: bool = False, count_eps: float = 0.0,
    nn: NearestNeighbours | None = None,
) -> torch.Tensor:
    """Density-aware Chamfer distance (DCD, Wu et al. 2021), the weakly supervised L_I term.

        DCD = (1 - w) / |P| sum_{p in P} (1 - exp(-alpha d(p, T)) c_PT / (n_T(t_p)^k + e))
            +      w  / |T| sum_{t in T} (1 - exp(-alpha d(t, P)) c_TP / (n_P(p_t)^k + e))

    where t_p is the nearest neighbour of p in T and n_T(t_p) is the number of points of
    P whose nearest neighbour in T is t_p (its query count, >= 1), symmetrically for n_P; the
    counts are constants (no gradient). The defaults are the DCD paper's form (Euclidean d,
    k = 1, w = 1/2, e = 0, c = 1). The authors' code (``xmfnet.config.RECIPES["reference-code"]``)
    uses ``squared=True`` (d^2 in the exponential), ``count_power=0.5``, ``target_weight=0.75``
    (on target -> pred), ``count_eps=1e-6`` and ``size_factor=True``: c_PT = |P| / |T| and
    c_TP = |T| / |P| (1 for clouds of equal size).

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float.
        alpha: temperature of the exponential.
        squared: use squared instead of Euclidean distances.
        count_power: k, the power of the query counts.
        target_weight: w, the weight of the target -> pred term.
        size_factor: scale each term by the size ratio of the clouds.
        count_eps: e, added to the powered counts.
        nn: ``nearest_neighbours(pred, target)`` when already computed.
    Returns:
        () float.
    """
    nn = nearest_neighbours(pred, target) if nn is None else nn
    d_pt = nn.dist_xy if squared else safe_sqrt(nn.dist_xy)
    d_tp = nn.dist_yx if squared else safe_sqrt(nn.dist_yx)
    n_t = _query_counts(nn.idx_xy, target.shape[1]).gather(1, nn.idx_xy)  # (B, N)
    n_p = _query_counts(nn.idx_yx, pred.shape[1]).gather(1, nn.idx_yx)  # (B, M)
    c_pt, c_tp = (pred.shape[1] / target.shape[1], target.shape[1] / pred.shape[1]) if size_factor else (1.0, 1.0)
    term_p = (1.0 - torch.exp(-alpha * d_pt) * c_pt / (n_t ** count_power + count_eps)).mean(1)
    term_t = (1.0 - torch.exp(-alpha * d_tp) * c_tp / (n_p ** count_power + count_eps)).mean(1)
    return ((1.0 - target_weight) * term_p + target_weight * term_t).mean()


def soft_fscore_loss(pred: torch.Tensor, target: torch.Tensor, threshold: float = FSCORE_THRESHOLD,
                     softness: float = 0.25, nn: NearestNeighbours | None = None) -> torch.Tensor:
    """1 - a differentiable F-score: the metric's counts of points within the threshold, each
    indicator [d^2 < tau] replaced by a sigmoid of (tau - d^2) / (softness tau).

        P~ = 1/|P| sum_p s(d(p, T)^2),  R~ = 1/|T| sum_t s(d(t, P)^2),  F~ = 2 P~ R~ / (P~ + R~)

    The Chamfer terms pull every point by its distance; this one pulls hardest on the points
    just outside the F-score's radius, the ones a small move turns into hits
    (``xmfnet.metrics.completion_metrics`` computes the hard counts; softness -> 0 gives them).

    Args:
        pred: (B, N, 3) float, target: (B, M, 3) float.
        threshold: tau, on squared distances (default: the protocol's, 0.001).
        softness: the sigmoid's width as a fraction of tau.
        nn: ``nearest_neighbours(pred, target)`` when already computed.
    Returns:
        () float, in [0, 1].
    """
    nn = nearest_neighbours(pred, target) if nn is None else nn
    scale = softness * threshold
    precision = torch.sigmoid((threshold - nn.dist_xy) / scale).mean(1)
    recall = torch.sigmoid((threshold - nn.dist_yx) / scale).mean(1)
    fscore = 2 * precision * recall / (precision + recall).clamp_min(1e-12)
    return (1.0 - fscore).mean()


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
    """Laplacian-of-Gaussian kernel, zero-sum, side 2 ceil(3 sigma) + 1: :func:`sampled_log_kernel`
    with its mean subtracted, so flat regions respond exactly 0.

    Returns:
        (S, S) float32.
    """
    k = sampled_log_kernel(2 * int(math.ceil(3.0 * sigma)) + 1, sigma).double()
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
    target = (_silhouette_like(rendered, silhouette) >= 0.5).to(rendered.dtype)
    weight = torch.where(silhouette_edge_band(target, sigma, band), eps, 1.0).to(rendered.dtype)
    return (weight * (rendered - target).abs()).mean()


def sampled_log_kernel(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """The continuous Laplacian of Gaussian sampled on a size x size grid, unnormalised:
    ``(x^2 + y^2 - 2 sigma^2) / sigma^4 * exp(-(x^2 + y^2) / (2 sigma^2)) / (2 pi sigma^2)``.
    With the defaults it is the 11 x 11 kernel the authors' code uses (negative at the centre,
    so its response is positive just outside a bright silhouette).

    Returns:
        (size, size) float32.
    """
    r = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    yy, xx = torch.meshgrid(r, r, indexing="ij")
    rr = xx * xx + yy * yy
    k = (rr - 2 * sigma**2) / sigma**4 * torch.exp(-rr / (2 * sigma**2)) / (2 * math.pi * sigma**2)
    return k.float()


def rendering_loss_mse(
    rendered: torch.Tensor,
    silhouette: torch.Tensor,
    eps: float = 0.4,
    threshold: float = 0.02,
    size: int = 11,
    sigma: float = 1.5,
) -> torch.Tensor:
    """The authors' code's rendering loss: mean over pixels of ``(M . (R(Y) - S))^2``, with
    S the binary silhouette and M = eps where the response of S to :func:`sampled_log_kernel`
    (zero padding) exceeds ``threshold`` (a band just outside the contour), 1 elsewhere.

    Args:
        rendered: (B, H, W) float.
        silhouette: (B, 1, H, W) or (B, H, W) float in {0, 1}, same H, W.
    Returns:
        () float.
    """
    target = _silhouette_like(rendered, silhouette).to(rendered.dtype)
    k = sampled_log_kernel(size, sigma).to(target.device, target.dtype)
    response = F.conv2d(target.unsqueeze(1), k.view(1, 1, size, size), padding=size // 2)[:, 0]
    weight = torch.where(response > threshold, eps, 1.0).to(rendered.dtype)
    return ((weight * (rendered - target)) ** 2).mean()


def _silhouette_like(rendered: torch.Tensor, silhouette: torch.Tensor) -> torch.Tensor:
    """(B, H, W) view of a (B, 1, H, W) or (B, H, W) silhouette, checked against the render's shape."""
    target = silhouette if silhouette.dim() == 3 else silhouette[:, 0]
    if target.shape != rendered.shape:
        raise ValueError(f"rendered {tuple(rendered.shape)} and silhouette {tuple(target.shape)} differ")
    return target
