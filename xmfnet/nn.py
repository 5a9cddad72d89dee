"""XMFnet network: point encoder, ResNet18 image encoder, attention fusion, AXform decoder.

Shapes below use the ``paper`` preset (B = batch):
    partial (B, 2048, 3) --PointEncoder--> point tokens (B, 128, 256)
    image (B, 3, 224, 224) --ImageEncoder--> image tokens (B, 196, 256)
    Fusion(point tokens, image tokens) -> (B, 128, 256)
    AXformDecoder -> (B, 8 * 128, 3), concatenated with FPS(partial, 1024) -> (B, 2048, 3)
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


class EdgeConv(nn.Module):
    """EdgeConv (Wang et al., DGCNN) on a kNN graph built in the input feature space.

    h_i = max_{j in kNN(i)} LeakyReLU_0.2(BN(theta (x_j - x_i) + phi x_i)),
    i.e. a shared 1x1 convolution on the edge feature [x_j - x_i, x_i]. The linear maps
    are applied per point before gathering (same result, k times fewer products).
    """

    def __init__(self, in_channels: int, out_channels: int, k: int):
        super().__init__()
        self.k = k
        self.theta = nn.Linear(in_channels, out_channels, bias=False)
        self.phi = nn.Linear(in_channels, out_channels, bias=False)
        self.bn = nn.BatchNorm1d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """
        Args:
            x: (B, N, C_in) float features (coordinates for the first layer).
        Returns:
            (B, N, C_out) float.
        """
        idx = knn_indices(x, x, self.k)  # (B, N, k), self included
        a = self.theta(x)
        centre = self.phi(x) - a
        edges = gather_points(a, idx) + centre.unsqueeze(2)  # (B, N, k, C_out)
        c = edges.shape[-1]
        edges = self.bn(edges.reshape(-1, c)).view_as(edges)
        return F.leaky_relu(edges, 0.2).amax(dim=2)


class GraphPool(nn.Module):
    """Self-attention graph pooling: score points on their kNN graph, keep the top ones.

    score_i = max_{j in kNN(i)} (theta . (x_j - x_i) + phi . x_i + b), a one-channel
    EdgeConv. The ``num_out`` best-scoring points are kept and their features are scaled
    by tanh(score), which is what lets the scorer receive gradients through the
    (non-differentiable) top-k selection.
    """

    def __init__(self, channels: int, k: int, num_out: int):
        super().__init__()
        self.k = k
        self.num_out = num_out
        self.theta = nn.Linear(channels, 1, bias=False)
        self.phi = nn.Linear(channels, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Args:
            x: (B, N, C) float, N >= num_out.
        Returns:
            pooled: (B, num_out, C) float, kept features times tanh(score).
            idx: (B, num_out) int64, kept point indices (by decreasing score).
        """
        idx = knn_indices(x, x, self.k)
        a = self.theta(x)  # (B, N, 1)
        score = (gather_points(a, idx) + (self.phi(x) - a).unsqueeze(2)).amax(dim=2).squeeze(-1)  # (B, N)
        top = score.topk(self.num_out, dim=1, sorted=True)
        pooled = gather_points(x, top.indices) * torch.tanh(top.values).unsqueeze(-1)
        return pooled, top.indices


class PointEncoder(nn.Module):
    """EdgeConv -> pool -> EdgeConv -> pool -> EdgeConv.

    (B, N, 3) -> (B, N, c1) -> (B, P1, c1) -> (B, P1, c2) -> (B, P2, c2) -> (B, P2, c3),
    paper: N=2048, P1=512, P2=128, (c1, c2, c3) = (64, 128, 256).
    """

    def __init__(self, config: XMFnetConfig):
        super().__init__()
        c1, c2, c3 = config.encoder_channels
        p1, p2 = config.encoder_points
        k1, k2, k3 = config.edge_k
        self.conv1 = EdgeConv(3, c1, k1)
        self.pool1 = GraphPool(c1, config.pool_k[0], p1)
        self.conv2 = EdgeConv(c1, c2, k2)
        self.pool2 = GraphPool(c2, config.pool_k[1], p2)
        self.conv3 = EdgeConv(c2, c3, k3)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """
        Args:
            points: (B, N, 3) float.
        Returns:
            (B, P2, F) float point tokens.
        """
        x, _ = self.pool1(self.conv1(points))
        x, _ = self.pool2(self.conv2(x))
        return self.conv3(x)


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
    """cross(image) -> self -> cross(image) -> self -> cross(features after the first self).

    In the unimodal variant the two image cross-attentions attend the point tokens
    themselves (self-attention); the last block is kept since it uses no image.
    """

    def __init__(self, dim: int, heads: int, unimodal: bool = False):
        super().__init__()
        self.unimodal = unimodal
        self.cross1 = AttentionBlock(dim, heads)
        self.self1 = AttentionBlock(dim, heads)
        self.cross2 = AttentionBlock(dim, heads)
        self.self2 = AttentionBlock(dim, heads)
        self.skip = AttentionBlock(dim, heads)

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
        x = self.cross1(points, points if self.unimodal else image)
        x = self.self1(x, x)
        low = x
        x = self.cross2(x, x if self.unimodal else image)
        x = self.self2(x, x)
        return self.skip(x, low)


# ----------------------------------------------------------------------------- decoder


class BranchLinear(nn.Module):
    """K independent linear maps applied at once.

    (B, T, C_in) (shared input) or (B, K, T, C_in) -> (B, K, T, C_out).
    """

    def __init__(self, branches: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default range
        self.weight = nn.Parameter(torch.empty(branches, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(branches, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        eq = "btc,kco->bkto" if x.dim() == 3 else "bktc,kco->bkto"
        return torch.einsum(eq, x, self.weight) + self.bias


class AXformDecoder(nn.Module):
    """AXform-style decoder: each branch attends over the tokens to emit M points.

    Per branch k: P_k = MLP_k(Z) (B, T, F') token projection; A_k = softmax_T(MLP'_k(Z))
    (B, T, M) attention of each of the M output points over the T tokens;
    Y_k = Linear_k(A_k^T P_k) (B, M, 3). Branches are concatenated: (B, K * M, 3).
    """

    def __init__(self, dim: int, hidden: int, branches: int, points: int):
        super().__init__()
        self.proj1 = BranchLinear(branches, dim, hidden)
        self.proj2 = BranchLinear(branches, hidden, hidden)
        self.att1 = BranchLinear(branches, dim, hidden)
        self.att2 = BranchLinear(branches, hidden, points)
        self.out = BranchLinear(branches, hidden, 3)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """
        Args:
            tokens: (B, T, F) float.
        Returns:
            (B, K * M, 3) float (at least float32, also under autocast).
        """
        feat = self.proj2(F.relu(self.proj1(tokens)))  # (B, K, T, F')
        weights = self.att2(F.relu(self.att1(tokens))).softmax(dim=2)  # (B, K, T, M), over tokens
        per_point = torch.einsum("bktm,bktf->bkmf", weights, feat)  # (B, K, M, F')
        # Coordinates in at least float32: bf16 would quantise them to ~1e-3, the scale of the metrics.
        with torch.autocast(tokens.device.type, enabled=False):
            xyz = self.out(per_point.to(torch.promote_types(per_point.dtype, torch.float32)))  # (B, K, M, 3)
        return xyz.flatten(1, 2)


# ----------------------------------------------------------------------------- full model


class XMFnet(nn.Module):
    """XMFnet (Aiello et al., NeurIPS 2022), multimodal or unimodal.

    forward(partial (B, N, 3), image (B, 3, H, W) in [0, 1] or None if unimodal)
        -> (B, config.output_points, 3): the decoder's K * M points followed by
        FPS(partial, keep_points) (FPS always starts at index 0, so inference is
        deterministic).
    """

    def __init__(self, config: XMFnetConfig | None = None):
        super().__init__()
        self.config = config = config or XMFnetConfig()
        self.point_encoder = PointEncoder(config)
        self.image_encoder = None if config.unimodal else ImageEncoder(config)
        self.fusion = Fusion(config.token_dim, config.num_heads, config.unimodal)
        self.decoder = AXformDecoder(config.token_dim, config.decoder_dim, config.decoder_branches, config.decoder_points)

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
