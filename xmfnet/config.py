"""Model and training configuration: plain dataclasses plus the named presets.

Both dataclasses round-trip through plain dicts (``to_dict`` / ``from_dict``) so that
checkpoints can store them and be read back with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

AMP_MODES = ("auto", "none", "bf16", "fp16")


def _tupled(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


class _DictMixin:
    def to_dict(self) -> dict[str, Any]:
        """Plain ``dict`` of the fields (tuples stay tuples)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        """Build from ``to_dict`` output; lists (e.g. from JSON) become tuples, unknown keys raise."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        return cls(**{k: _tupled(v) for k, v in data.items()})

    def replace(self, **changes: Any):
        """Copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class XMFnetConfig(_DictMixin):
    """Architecture of XMFnet. Defaults are the paper's values (the ``paper`` preset).

    Points:
        num_points: N, points fed to the encoder; larger partials are reduced to N by
            farthest point sampling (FPS), smaller ones are rejected.
        keep_points: points of FPS(partial) appended to the decoder output (paper: 1024).
        Output size = decoder_branches * decoder_points + keep_points (paper: 2048).
    Point encoder (EdgeConv + self-attention graph pooling, DGCNN-style dynamic graphs):
        encoder_channels: output channels of the three EdgeConv stages; the last one is
            the token width F used by fusion and decoder.
        encoder_points: points kept by the two pooling stages (2048 -> 512 -> 128).
        edge_k: neighbours of the EdgeConv at each of the three resolutions.
        pool_k: neighbours of the graph used to score points in the two pooling stages.
    Image encoder (ResNet18 trunk through layer3, torchvision parameter names):
        image_size: side of the square image the encoder sees; other sizes are resized.
        image_widths: channels of (stem, layer1, layer2, layer3); resnet18 is (64, 64, 128, 256).
            Tokens are layer3 features, (image_size / 16)^2 of them, projected to F by a
            linear layer only when layer3's width differs from F.
        image_blocks: BasicBlocks per layer (resnet18: 2, 2, 2).
        image_normalize: apply ImageNet mean/std inside the model (useful with
            pretrained torchvision weights; the reference trains from scratch without it).
    Fusion:
        num_heads: heads of every multi-head attention (F must be divisible by it).
        unimodal: drop the image branch; cross-attentions become self-attentions.
    Decoder (AXform-style branches):
        decoder_branches: K branches; decoder_points: M points per branch;
        decoder_dim: F', width of the per-branch token projection.
    """

    num_points: int = 2048
    keep_points: int = 1024
    encoder_channels: tuple[int, int, int] = (64, 128, 256)
    encoder_points: tuple[int, int] = (512, 128)
    edge_k: tuple[int, int, int] = (20, 16, 6)
    pool_k: tuple[int, int] = (16, 6)
    image_size: int = 224
    image_widths: tuple[int, int, int, int] = (64, 64, 128, 256)
    image_blocks: tuple[int, int, int] = (2, 2, 2)
    image_normalize: bool = False
    num_heads: int = 4
    unimodal: bool = False
    decoder_branches: int = 8
    decoder_points: int = 128
    decoder_dim: int = 128

    def __post_init__(self) -> None:
        p1, p2 = self.encoder_points
        if not self.num_points >= p1 >= p2 >= 1:
            raise ValueError(f"need num_points >= encoder_points[0] >= encoder_points[1]; got {self.num_points}, {self.encoder_points}")
        if not 0 <= self.keep_points <= self.num_points:
            raise ValueError(f"keep_points must be in [0, num_points], got {self.keep_points}")
        for k, n, name in ((self.edge_k[0], self.num_points, "edge_k[0]"), (self.pool_k[0], self.num_points, "pool_k[0]"),
                           (self.edge_k[1], p1, "edge_k[1]"), (self.pool_k[1], p1, "pool_k[1]"), (self.edge_k[2], p2, "edge_k[2]")):
            if not 1 <= k <= n:
                raise ValueError(f"{name}={k} must be in [1, {n}] (points at that stage)")
        if self.token_dim % self.num_heads:
            raise ValueError(f"token width {self.token_dim} not divisible by num_heads={self.num_heads}")
        if self.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16 (ResNet stride), got {self.image_size}")

    @property
    def token_dim(self) -> int:
        """F, the width of point and image tokens."""
        return self.encoder_channels[-1]

    @property
    def output_points(self) -> int:
        return self.decoder_branches * self.decoder_points + self.keep_points

    @property
    def image_tokens(self) -> int:
        return (self.image_size // 16) ** 2


@dataclass(frozen=True)
class TrainConfig(_DictMixin):
    """Training hyper-parameters (defaults: the paper's).

    mode: "supervised" (L1 Chamfer to the GT) or "weak" (alternating L_PC / L_I steps,
        paper section 3.2).
    epochs, lr, milestones, gamma: Adam at ``lr``, divided by ``1/gamma`` at each
        milestone epoch (MultiStepLR stepped once per epoch).
    batch_size: per-process batch the loaders are asked for (informational for the trainer).
    weight_decay, grad_clip: Adam weight decay; optional max gradient norm.
    amp: mixed precision: "auto" (bf16 autocast on CUDA, none elsewhere), "none", or
        "bf16" / "fp16" autocast on any device (fp16 with loss scaling; on CPUs without
        native half-precision units both run slower than float32).
    beta: weight of the pred -> pseudo-GT term of the weighted Chamfer (eq. 7); the
        pseudo-GT -> pred term gets 1 - beta. 0.25 follows the reference's 0.75 / 0.25
        split with the large weight on covering the (incomplete) pseudo-GT.
    dcd_alpha: alpha of the density-aware Chamfer (reference code: 40); dcd_squared
        uses squared distances inside the exponential (the DCD authors' code) instead
        of Euclidean ones (the DCD paper's formula).
    render_lambda, render_eps, render_radius: rendering loss weight, edge-band weight
        and splat radius (normalised units, see ``xmfnet.render``).
    log_sigma, edge_band: LoG sigma and band half-width, in pixels of the render.
    render_size: render (and compare silhouettes) at this square size instead of the
        silhouette's own; intrinsics are rescaled. None keeps the input resolution.
    resample_in_image_step: feed resampled partials in the L_I step too (else originals).
    seed: seeds model initialisation and the augmentation generator (offset by rank).
    log_every: steps between JSONL records; save_every: epochs between numbered
        checkpoints (``last.pt`` is written every epoch).
    """

    mode: str = "supervised"
    epochs: int = 200
    batch_size: int = 128
    lr: float = 1e-3
    milestones: tuple[int, ...] = (25, 125)
    gamma: float = 0.1
    weight_decay: float = 0.0
    grad_clip: float | None = None
    amp: str = "auto"
    beta: float = 0.25
    dcd_alpha: float = 40.0
    dcd_squared: bool = False
    render_lambda: float = 0.15
    render_eps: float = 0.4
    render_radius: float = 0.025
    log_sigma: float = 1.0
    edge_band: int = 2
    render_size: int | None = None
    resample_in_image_step: bool = True
    seed: int = 0
    log_every: int = 1
    save_every: int = 10

    def __post_init__(self) -> None:
        if self.mode not in ("supervised", "weak"):
            raise ValueError(f"mode must be 'supervised' or 'weak', got {self.mode!r}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {self.amp!r}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")


PRESETS: dict[str, XMFnetConfig] = {
    # The paper's network (section 3 / 4.1).
    "paper": XMFnetConfig(),
    # Same topology, scaled down to run in seconds on a CPU: 512 points in and out,
    # 64x64 images (16 tokens), narrower widths.
    "small": XMFnetConfig(
        num_points=512,
        keep_points=256,
        encoder_channels=(32, 64, 64),
        encoder_points=(128, 32),
        edge_k=(16, 12, 6),
        pool_k=(12, 6),
        image_size=64,
        image_widths=(16, 16, 32, 64),
        num_heads=4,
        decoder_branches=4,
        decoder_points=64,
        decoder_dim=64,
    ),
}


def get_config(preset: str = "paper", **overrides: Any) -> XMFnetConfig:
    """Named preset with optional field overrides, e.g. ``get_config("small", unimodal=True)``."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides) if overrides else PRESETS[preset]
