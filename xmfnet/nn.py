"""XMFnet network: point encoder, ResNet18 image encoder, attention fusion, branch decoder.

The authors' networks (``paper`` and ``paper-weak`` presets) parameter for parameter; their
checkpoints convert to and from ours with :mod:`xmfnet.checkpoints`. Shapes below use the
``paper`` preset (B = batch):
    partial (B, 2048, 3) --PointEncoder--> point tokens (B, 128, 256)
    image (B, 3, 224, 224) --ImageEncoder--> image tokens (B, 196, 256)
    Fusion(point tokens, image tokens) -> (B, 128, 256)
    BranchDecoder -> (B, 8 * 128, 3), concatenated with FPS(partial, 1024) -> (B, 2048, 3)
    (paper-weak: 8 fusion blocks, BranchDecoder -> (B, 8 * 256, 3) and nothing appended).
"""

from __future__ import annotations

import math
import os

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import XMFnetConfig
from .ops import gather_points, knn_indices, sample_farthest_points

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------- point encoder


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


# ----------------------------------------------------------------------------- image encoder


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock, with the same attribute (= state dict) names."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetTrunk(nn.Module):
    """ResNet18 through layer3 (output stride 16), torchvision parameter names.

    (B, 3, H, W) -> (B, widths[3], H/16, W/16). With the default widths the state dict
    keys and shapes equal torchvision ``resnet18()``'s minus ``layer4.*`` and ``fc.*``.
    """

    def __init__(self, widths: tuple[int, int, int, int] = (64, 64, 128, 256), blocks: tuple[int, int, int] = (2, 2, 2)):
        super().__init__()
        w0, w1, w2, w3 = widths
        self.conv1 = nn.Conv2d(3, w0, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w0)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._layer(w0, w1, blocks[0], 1)
        self.layer2 = self._layer(w1, w2, blocks[1], 2)
        self.layer3 = self._layer(w2, w3, blocks[2], 2)
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    @staticmethod
    def _layer(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
        return nn.Sequential(BasicBlock(cin, cout, stride), *(BasicBlock(cout, cout) for _ in range(n - 1)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer3(self.layer2(self.layer1(x)))


class ImageEncoder(nn.Module):
    """Image -> tokens: resize to ``image_size``, ResNet trunk, flatten the 16x-down grid.

    (B, 3, H, W) in [0, 1] -> (B, (image_size/16)^2, F); paper: 196 tokens of 256.
    """

    def __init__(self, config: XMFnetConfig):
        super().__init__()
        self.image_size = config.image_size
        self.normalize = config.image_normalize
        self.backbone = ResNetTrunk(config.image_widths, config.image_blocks)
        width = config.image_widths[-1]
        self.proj = nn.Identity() if width == config.token_dim else nn.Linear(width, config.token_dim)
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """
        Args:
            image: (B, 3, H, W) float in [0, 1].
        Returns:
            (B, T, F) float tokens, row-major over the feature grid.
        """
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"expected (B, 3, H, W) images, got {tuple(image.shape)}")
        if image.shape[-2:] != (self.image_size, self.image_size):
            image = F.interpolate(image, size=(self.image_size, self.image_size), mode="bilinear",
                                  align_corners=False, antialias=True)
        if self.normalize:
            image = (image - self.mean) / self.std
        feat = self.backbone(image)  # (B, C, h, w)
        return self.proj(feat.flatten(2).transpose(1, 2))


def load_resnet18_weights(module: nn.Module, path: str | os.PathLike) -> None:
    """Load a torchvision resnet18 state dict file into a :class:`ResNetTrunk`.

    The file is read with ``torch.load(weights_only=True)``; ``layer4.*`` and ``fc.*``
    entries are dropped and the rest must match the trunk exactly (strict keys and
    shapes), so a wrong or truncated file fails loudly. Files that wrap the state dict
    as ``{"state_dict": ...}`` are accepted too.

    Args:
        module: a :class:`ResNetTrunk` built with the default resnet18 widths and blocks,
            or a multimodal :class:`XMFnet` (its image backbone is loaded).
        path: file written by ``torch.save(torchvision.models.resnet18(...).state_dict())``.
    """
    if isinstance(module, XMFnet):
        if module.image_encoder is None:
            raise ValueError("a unimodal XMFnet has no image encoder to load weights into")
        module = module.image_encoder.backbone
    if not isinstance(module, ResNetTrunk):
        raise TypeError(f"expected a ResNetTrunk or XMFnet, got {type(module).__name__}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    kept = {k: v for k, v in state.items() if not (k.startswith("layer4.") or k.startswith("fc."))}
    module.load_state_dict(kept, strict=True)


# ----------------------------------------------------------------------------- fusion


class AttentionBlock(nn.Module):
    """LayerNorm(q + MultiheadAttention(q, kv, kv)): the residual attention unit of the fusion.

    q: (B, Tq, F), kv: (B, Tk, F) -> (B, Tq, F).
    """

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        return self.norm(q + self.attn(q, kv, kv, need_weights=False)[0])


class Fusion(nn.Module):
    """A chain of attention blocks over the point tokens (``config.fusion_blocks``).

    "self" blocks attend the tokens, "cross" blocks the image tokens, "skip" blocks the
    output of block ``fusion_skip_from``. Supervised: cross, self (saved), cross, self, skip;
    weakly supervised: self, cross, self (saved), cross, self, skip, cross, self. In the
    unimodal variant "cross" blocks attend the point tokens themselves.
    """

    def __init__(self, config: XMFnetConfig):
        super().__init__()
        self.kinds = config.fusion_blocks
        self.skip_from = config.fusion_skip_from
        self.unimodal = config.unimodal
        self.blocks = nn.ModuleList(AttentionBlock(config.token_dim, config.num_heads) for _ in self.kinds)

    def forward(self, points: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            points: (B, T, F) point tokens.
            image: (B, T_img, F) image tokens; ignored (may be None) when unimodal.
        Returns:
            (B, T, F) fused tokens.
        """
        if not self.unimodal and image is None:
            raise ValueError("the multimodal model needs image tokens")
        x, saved = points, None
        for i, (kind, block) in enumerate(zip(self.kinds, self.blocks)):
            if kind == "self" or (kind == "cross" and self.unimodal):
                x = block(x, x)
            elif kind == "cross":
                x = block(x, image)
            else:
                x = block(x, saved)
            if i == self.skip_from:
                saved = x
        return x


# ----------------------------------------------------------------------------- decoder


class BranchLinear(nn.Module):
    """K independent 1x1 maps on channels-first features, one batched matmul.

    (C_in, L) (shared by all branches) or (K, C_in, L) -> (K, C_out, L); ``weight`` is
    (K, C_out, C_in) and ``bias`` (K, C_out), branch k holding the reference's branch-k
    ``Linear`` / ``Conv1d`` weight (without the conv's trailing 1). Initialised like
    PyTorch's Linear/Conv1d: U(-1/sqrt(C_in), 1/sqrt(C_in)) for weight and bias.
    """

    def __init__(self, branches: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(branches, out_features, in_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(branches, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # one (K * C_out, C_in) GEMM for the shared input
            K, O, C = self.weight.shape
            y = (self.weight.reshape(K * O, C) @ x).view(K, O, -1)
        else:
            y = torch.bmm(self.weight, x)
        return y + self.bias.unsqueeze(-1).to(y.dtype)


class BranchBatchNorm(nn.Module):
    """K independent BatchNorms over channels-first (K, C, L) features, one ``batch_norm``
    call: branch k's statistics are over its L = B x T positions, as a BatchNorm1d on that
    branch's (B, C, T) would compute them. Parameters and buffers are (K, C), with one
    ``num_batches_tracked`` per branch (K,) so the reference's per-branch entries round-trip.
    """

    def __init__(self, branches: int, channels: int, eps: float = 1e-5, momentum: float = 0.1):
        super().__init__()
        self.eps, self.momentum = eps, momentum
        self.weight = nn.Parameter(torch.ones(branches, channels))
        self.bias = nn.Parameter(torch.zeros(branches, channels))
        self.register_buffer("running_mean", torch.zeros(branches, channels))
        self.register_buffer("running_var", torch.ones(branches, channels))
        self.register_buffer("num_batches_tracked", torch.zeros(branches, dtype=torch.long))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        K, C, L = x.shape
        if self.training:
            self.num_batches_tracked.add_(1)
        y = F.batch_norm(x.reshape(1, K * C, L), self.running_mean.view(-1), self.running_var.view(-1),
                         self.weight.view(-1), self.bias.view(-1), self.training, self.momentum, self.eps)
        return y.view(K, C, L)


class BranchDecoder(nn.Module):
    """The decoder: K independent branches, each emitting M points from the fused tokens.

    Branch k: Z_k = MLP_k(tokens), every layer Linear + BN + ReLU (the last too), (B, T, D);
    attention rows A_k = softmax over the T tokens of Conv_k(Z_k), the 1x1 convs
    D -> h1 (BN, ReLU) -> h2 (BN, ReLU) -> M, (B, M, T); points Y_k = Conv1d_k(A_k Z_k),
    D -> 3 with bias, (B, M, 3). Output: the branches' points one after another,
    (B, K * M, 3). All branches run together as batched matmuls over (K, channels, B x T)
    features; the layers hold the branches' weights stacked (``BranchLinear``,
    ``BranchBatchNorm``).
    """

    def __init__(self, dim: int, config: XMFnetConfig):
        super().__init__()
        K, D, M = config.decoder_branches, config.decoder_dim, config.decoder_points
        widths = (dim, *config.decoder_mlp, D)
        self.mapping = nn.ModuleList(BranchLinear(K, a, b) for a, b in zip(widths, widths[1:]))
        self.mapping_bn = nn.ModuleList(BranchBatchNorm(K, b) for b in widths[1:])
        att = (D, *config.decoder_attention, M)
        self.attention = nn.ModuleList(BranchLinear(K, a, b) for a, b in zip(att, att[1:]))
        self.attention_bn = nn.ModuleList(BranchBatchNorm(K, b) for b in att[1:-1])
        self.out = BranchLinear(K, D, 3)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """
        Args:
            tokens: (B, T, F) float.
        Returns:
            (B, K * M, 3) float (at least float32, also under autocast).
        """
        B, T, _ = tokens.shape
        z = tokens.reshape(B * T, -1).t()  # (F, B*T), shared by every branch
        for linear, bn in zip(self.mapping, self.mapping_bn):
            z = F.relu(bn(linear(z)))  # (K, C, B*T)
        a = z
        for i, linear in enumerate(self.attention):
            a = linear(a)
            if i < len(self.attention_bn):
                a = F.relu(self.attention_bn[i](a))
        K, M, D = a.shape[0], a.shape[1], z.shape[1]
        weights = a.view(K, M, B, T).softmax(dim=-1)  # over the tokens
        feat = torch.einsum("kmbt,kdbt->kbmd", weights, z.view(K, D, B, T))  # (K, B, M, D)
        # Coordinates in at least float32: bf16 would quantise them to ~1e-3, the scale of the metrics.
        with torch.autocast(tokens.device.type, enabled=False):
            feat = feat.to(torch.promote_types(feat.dtype, torch.float32))
            xyz = torch.einsum("kbmd,kod->bkmo", feat, self.out.weight) + self.out.bias.view(1, K, 1, 3)
        return xyz.reshape(B, K * M, 3)


# ----------------------------------------------------------------------------- full model


class XMFnet(nn.Module):
    """XMFnet (Aiello et al., NeurIPS 2022), multimodal or unimodal, supervised or weak.

    forward(partial (B, N, 3), image (B, 3, H, W) in [0, 1] or None if unimodal)
        -> (B, config.output_points, 3): the decoder's K * M points followed by
        FPS(partial, keep_points) (none for the weak network; FPS always starts at index 0,
        so inference is deterministic).
    """

    def __init__(self, config: XMFnetConfig | None = None):
        super().__init__()
        self.config = config = config or XMFnetConfig()
        self.point_encoder = PointEncoder(config)
        self.image_encoder = None if config.unimodal else ImageEncoder(config)
        self.fusion = Fusion(config)
        self.decoder = BranchDecoder(config.token_dim, config)

    def forward(self, partial: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        cfg = self.config
        if partial.dim() != 3 or partial.shape[-1] != 3:
            raise ValueError(f"expected (B, N, 3) partial clouds, got {tuple(partial.shape)}")
        n = partial.shape[1]
        if n < cfg.num_points:
            raise ValueError(f"partial has {n} points, the model needs at least num_points={cfg.num_points}")
        # One FPS run serves both uses: its prefix is FPS(partial, keep_points).
        n_fps = cfg.num_points if n > cfg.num_points else cfg.keep_points
        idx = sample_farthest_points(partial, n_fps)[1] if n_fps > 0 else None
        x = gather_points(partial, idx) if n > cfg.num_points else partial
        tokens = self.point_encoder(x)
        if self.image_encoder is not None and image is None:
            raise ValueError("the multimodal model needs an image; build it with unimodal=True to run without")
        image_tokens = None if self.image_encoder is None else self.image_encoder(image)
        coarse = self.decoder(self.fusion(tokens, image_tokens))
        if cfg.keep_points == 0:
            return coarse
        kept = gather_points(partial, idx[:, : cfg.keep_points]).to(coarse.dtype)  # exact input points
        return torch.cat([coarse, kept], dim=1)


def reference_init_(model: XMFnet) -> XMFnet:
    """Re-initialise in place as the authors' training script does: the weights of every
    layer that is a convolution there (point encoder, image encoder, the decoder's
    attention convs and output) ~ N(0, 0.02), every BatchNorm weight ~ N(1, 0.02) and bias 0.
    Biases of convolutions and all linear / attention / LayerNorm layers keep their
    (PyTorch default) values, as the script leaves them. Draws from torch's global RNG.
    """
    convs = [m.conv.weight for m in model.modules() if isinstance(m, (EdgeConv, PointHead))]
    convs += [m.score.weight for m in model.modules() if isinstance(m, EdgePool)]
    convs += [m.weight for m in model.modules() if isinstance(m, nn.Conv2d)]
    convs += [m.weight for m in (*model.decoder.attention, model.decoder.out)]
    with torch.no_grad():
        for w in convs:
            w.normal_(0.0, 0.02)
        for m in model.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d, BranchBatchNorm)):
                m.weight.normal_(1.0, 0.02)
                m.bias.zero_()
    return model
