"""XMFnet network: the attention fusion, the branch decoder and the full model.

The authors' networks (``paper`` and ``paper-weak`` presets) parameter for parameter; their
checkpoints convert to and from ours with :mod:`xmfnet.checkpoints`. The encoders have their
own modules (:mod:`xmfnet.point_encoder`, :mod:`xmfnet.image_encoder`). Shapes below use the
``paper`` preset (B = batch):
    partial (B, 2048, 3) --PointEncoder--> point tokens (B, 128, 256)
    image (B, 3, 224, 224) --ImageEncoder--> image tokens (B, 196, 256)
    Fusion(point tokens, image tokens) -> (B, 128, 256)
    BranchDecoder -> (B, 8 * 128, 3), concatenated with FPS(partial, 1024) -> (B, 2048, 3)
    (paper-weak: 8 fusion blocks, BranchDecoder -> (B, 8 * 256, 3) and nothing appended).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import XMFnetConfig
from .image_encoder import ImageEncoder
from .ops import gather_points, sample_farthest_points
from .point_encoder import EdgeConv, EdgePool, PointEncoder, PointHead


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
