"""XMFnet's point encoder: EdgeConv layers and edge pooling on kNN graphs in feature space.

partial (B, N, 3) --PointEncoder--> point tokens (B, P2, F); ``paper``: (B, 2048, 3) -> (B, 128, 256).
Parameter names are the ones :mod:`xmfnet.checkpoints` maps to the authors' DGCNN encoder.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import XMFnetConfig
from .ops import gather_points, knn_indices


def _split_edge_weight(weight: torch.Tensor, channels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A 1x1 conv W = [W_d | W_c] on the edge feature [x_j - x_i, x_i] equals
    W_d x_j + (W_c - W_d) x_i: the maps to apply to neighbours and to centres, per point."""
    w_d, w_c = weight[:, :channels], weight[:, channels:]
    return w_d, w_c - w_d


def _edge_terms(x: torch.Tensor, weight: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-point terms of a 1x1 conv on the kNN edge features of x.

    Args:
        x: (B, N, C) float; weight: (O, 2C) float.
    Returns:
        idx: (B, N, k) int64, the k nearest points of each point in feature space (self first);
        neighbour: (B, N, O) float, ``W_d x_j`` of every point j (gather it with idx);
        centre: (B, N, O) float, ``(W_c - W_d) x_i``.
        The edge value of (i, j) is ``neighbour[j] + centre[i]``.
    """
    idx = knn_indices(x, x, k)
    w_nb, w_ctr = _split_edge_weight(weight, x.shape[-1])
    return idx, x @ w_nb.t(), x @ w_ctr.t()


class _EdgeMoments(torch.autograd.Function):
    """Mean and biased variance over every edge value ``e_ik = neighbour[idx_ik] + centre_i``,
    per channel, with gradients in closed form on the (B, N, C) terms: autograd through the
    (B, N, k, C) edge tensor would keep it alive and take several full passes over it.

    With E = B N k edges, g_m, g_v the upstream gradients, deg_j the times point j is a
    neighbour, s_i = sum_k neighbour[idx_ik] and t_j = sum of centre_i over the edges into j:
        dL/d neighbour_j = deg_j g_m / E + 2 g_v / E (deg_j (neighbour_j - mean) + t_j)
        dL/d centre_i    =     k g_m / E + 2 g_v / E (s_i + k (centre_i - mean))
    """

    @staticmethod
    def forward(ctx, neighbour, centre, idx, edges):
        # edges: (B, N, k, C), neighbour[idx] + centre[:, :, None], computed by the caller.
        work = edges.to(torch.promote_types(edges.dtype, torch.float32))
        k = idx.shape[2]
        summed = work.sum(2)  # (B, N, C)
        mean = summed.sum((0, 1)) / (work.numel() // work.shape[-1])
        var = (work - mean).square_().mean((0, 1, 2))
        ctx.save_for_backward(neighbour, centre, idx, summed - k * centre.to(summed.dtype), mean)
        return mean, var

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_mean, g_var):
        neighbour, centre, idx, nb_sum, mean = ctx.saved_tensors
        B, N, k = idx.shape
        C = centre.shape[-1]
        E = B * N * k
        flat = (idx + torch.arange(B, device=idx.device).view(B, 1, 1) * N).reshape(-1)
        # A scatter, not torch.bincount: bincount reads its input's maximum on the host.
        deg = torch.zeros(B * N, dtype=mean.dtype, device=idx.device).index_add_(
            0, flat, torch.ones_like(flat, dtype=mean.dtype)).view(B, N, 1)
        into = centre.to(mean.dtype).reshape(B * N, 1, C).expand(-1, k, -1).reshape(E, C)
        t = torch.zeros(B * N, C, dtype=mean.dtype, device=centre.device).index_add_(0, flat, into).view(B, N, C)
        a, b = g_mean / E, 2 * g_var / E
        g_nb = deg * a + b * (deg * (neighbour.to(mean.dtype) - mean) + t)
        g_ctr = k * a + b * (nb_sum + k * (centre.to(mean.dtype) - mean))
        return g_nb.to(neighbour.dtype), g_ctr.to(centre.dtype), None, None


def _edge_batch_norm_stats(bn: nn.BatchNorm1d, neighbour, centre, idx, edges):
    """Mean and variance a BatchNorm normalises the edges with, (C,) each in at least
    float32, updating its running statistics exactly as ``nn.BatchNorm1d`` does in training."""
    if not bn.training:
        return bn.running_mean, bn.running_var
    mean, var = _EdgeMoments.apply(neighbour, centre, idx, edges)
    with torch.no_grad():
        n = edges.numel() // edges.shape[-1]
        bn.num_batches_tracked.add_(1)
        bn.running_mean.lerp_(mean.to(bn.running_mean.dtype), bn.momentum)
        bn.running_var.lerp_((var * (n / max(n - 1, 1))).to(bn.running_var.dtype), bn.momentum)
    return mean, var


class EdgeConv(nn.Module):
    """EdgeConv (Wang et al., DGCNN) on a kNN graph built in the input feature space.

    h_i = max_{j in kNN(i)} LeakyReLU_0.2(BN(W [x_j - x_i, x_i])), W a 1x1 conv without bias
    (``conv.weight`` (C_out, 2 C_in), the reference's ``Conv2d`` weight without its 1x1).

    Two exact shortcuts: W is applied per point before gathering (k times fewer products),
    and since BN followed by LeakyReLU is monotonic in each channel (increasing where the
    BN scale gamma / sigma is >= 0, decreasing where it is < 0), the max over neighbours is
    taken before them, on the max or min edge value of that channel. The BN statistics
    still cover every edge, as in the reference.
    """

    def __init__(self, in_channels: int, out_channels: int, k: int):
        super().__init__()
        self.k = k
        self.conv = nn.Linear(2 * in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x: (B, N, C_in) float features (coordinates for the first layer).
        Returns:
            (B, N, C_out) float.
        """
        idx, neighbour, centre = _edge_terms(x, self.conv.weight, self.k)
        with torch.no_grad():
            edges = gather_points(neighbour, idx) + centre.unsqueeze(2)  # (B, N, k, C_out)
        mean, var = _edge_batch_norm_stats(self.bn, neighbour, centre, idx, edges)
        scale = self.bn.weight * torch.rsqrt(var + self.bn.eps)
        shift = self.bn.bias - mean * scale
        with torch.no_grad():  # which neighbour holds each channel's max (min where scale < 0)
            sign = torch.where(scale >= 0, 1.0, -1.0).to(edges.dtype)
            chosen = idx.gather(2, (edges * sign).max(dim=2).indices)  # (B, N, C_out) point indices
        del edges
        # The chosen edges again, from (B, N, C_out) terms: gradients skip the (B, N, k, C_out) tensor.
        extreme = neighbour.gather(1, chosen) + centre
        return F.leaky_relu(extreme.to(scale.dtype) * scale + shift, 0.2)  # the affine in >= float32


class EdgePool(nn.Module):
    """Edge pooling: score points on their kNN graph, keep the best ``num_out``.

    score_i = ReLU(max_{j in kNN(i)} (w . [x_j - x_i, x_i] + b)), a one-channel EdgeConv
    (``score.weight`` (1, 2C), ``score.bias`` (1,)). The ``num_out`` best-scoring points are
    kept (by decreasing score) and their features scaled by tanh(score), which lets the scorer
    receive gradients through the selection.
    """

    def __init__(self, channels: int, k: int, num_out: int):
        super().__init__()
        self.k = k
        self.num_out = num_out
        self.score = nn.Linear(2 * channels, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Args:
            x: (B, N, C) float, N >= num_out.
        Returns:
            pooled: (B, num_out, C) float, kept features times tanh(score).
            idx: (B, num_out) int64, kept point indices (by decreasing score).
        """
        idx, neighbour, centre = _edge_terms(x, self.score.weight, self.k)
        best = gather_points(neighbour, idx).amax(dim=2)  # (B, N, 1)
        score = F.relu((best + centre + self.score.bias).squeeze(-1))  # (B, N)
        top = score.topk(self.num_out, dim=1, sorted=True)
        return gather_points(x, top.indices) * torch.tanh(top.values).unsqueeze(-1), top.indices


class PointHead(nn.Module):
    """Per-point LeakyReLU_0.2(BN(W x)), W without bias: (B, N, C_in) -> (B, N, C_out)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Linear(in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        return F.leaky_relu(self.bn(y.reshape(-1, y.shape[-1])).view_as(y), 0.2)


class PointEncoder(nn.Module):
    """EdgeConv, EdgeConv, pool, EdgeConv, pool, EdgeConv, per-point head.

    (B, N, 3) -> (B, N, c1) -> (B, N, c2) -> (B, P1, c2) -> (B, P1, c3) -> (B, P2, c3)
    -> (B, P2, c4) -> (B, P2, F); paper: N = 2048, P1 = 512, P2 = 128,
    (c1, c2, c3, c4) = (64, 64, 128, 256), F = 256, every EdgeConv with k = 20.
    """

    def __init__(self, config: XMFnetConfig):
        super().__init__()
        c1, c2, c3, c4 = config.edge_channels
        p1, p2 = config.encoder_points
        k = config.edge_k
        self.conv1 = EdgeConv(3, c1, k)
        self.conv2 = EdgeConv(c1, c2, k)
        self.pool1 = EdgePool(c2, config.pool_k[0], p1)
        self.conv3 = EdgeConv(c2, c3, k)
        self.pool2 = EdgePool(c3, config.pool_k[1], p2)
        self.conv4 = EdgeConv(c3, c4, k)
        self.head = PointHead(c4, config.token_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """
        Args:
            points: (B, N, 3) float.
        Returns:
            (B, P2, F) float point tokens.
        """
        x, _ = self.pool1(self.conv2(self.conv1(points)))
        x, _ = self.pool2(self.conv3(x))
        return self.head(self.conv4(x))
