"""Model and training configuration: plain dataclasses plus the named presets.

Both dataclasses round-trip through plain dicts (``to_dict`` / ``from_dict``) so that
checkpoints can store them and be read back with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from .modes import MODES, TrainingMode, canonical_mode, training_mode

AMP_MODES = ("auto", "none", "bf16", "fp16")
INIT_MODES = ("default", "reference")


def knob(default: Any, help: str, choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with its default, its help text and, for a name, the ones allowed: the one
    home of each. The command line's options are made from them (``xmfnet.options``);
    ``tests/test_defaults.py`` checks that no option declares another default."""
    return field(default=default, metadata={"help": help, "choices": choices})


def _field(cls: type, name: str) -> dataclasses.Field:
    try:
        return cls.__dataclass_fields__[name]
    except KeyError:
        raise KeyError(f"{cls.__name__} has no field {name!r}") from None


def default_of(cls: type, name: str) -> Any:
    """The default of dataclass ``cls``'s field ``name``."""
    return _field(cls, name).default


def help_of(cls: type, name: str) -> str | None:
    """The help text of dataclass ``cls``'s field ``name`` (declared with :func:`knob`)."""
    return _field(cls, name).metadata.get("help")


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


FUSION_BLOCKS = ("self", "cross", "skip")
SUPERVISED_FUSION = ("cross", "self", "cross", "self", "skip")
WEAK_FUSION = ("self", "cross", "self", "cross", "self", "skip", "cross", "self")


@dataclass(frozen=True)
class XMFnetConfig(_DictMixin):
    """Architecture of XMFnet. Defaults are the authors' supervised network (``paper``).

    Points:
        num_points: N, points fed to the encoder; larger partials are reduced to N by
            farthest point sampling (FPS, from index 0), smaller ones are rejected.
        keep_points: points of FPS(partial) appended to the decoder output (supervised
            1024, weakly supervised 0). Output size = decoder_branches * decoder_points
            + keep_points (2048 for both paper networks).
    Point encoder (DGCNN-style EdgeConvs on dynamic kNN graphs + edge pooling):
        edge_channels: widths of the four EdgeConvs: two at N points, one after each pooling.
        token_dim: F, width of the final per-point layer (and of every token).
        encoder_points: points kept by the two pooling stages (2048 -> 512 -> 128).
        edge_k: neighbours of every EdgeConv graph (self included).
        pool_k: neighbours of the graph that scores points in each pooling stage.
    Image encoder (ResNet18 trunk through layer3, torchvision parameter names):
        image_size: side of the square image the encoder sees; other sizes are resized.
        image_widths: channels of (stem, layer1, layer2, layer3); resnet18 is (64, 64, 128, 256).
            Tokens are layer3 features, (image_size / 16)^2 of them, projected to F by a
            linear layer only when layer3's width differs from F.
        image_blocks: BasicBlocks per layer (resnet18: 2, 2, 2).
        image_normalize: apply ImageNet mean/std inside the model (useful with
            pretrained torchvision weights; the reference trains from scratch without it).
    Fusion (each block LayerNorm(q + MultiheadAttention(q, kv, kv))):
        fusion_blocks: the blocks in order: "self" (kv = the tokens), "cross" (kv = image
            tokens), "skip" (kv = the output of block ``fusion_skip_from``).
        fusion_skip_from: index of the block whose output the "skip" blocks attend.
        num_heads: heads of every attention (F must be divisible by it).
        unimodal: drop the image branch; "cross" blocks attend the tokens themselves.
    Decoder (8 independent branches, each a mapping MLP and an attention point generator):
        decoder_branches: K; decoder_points: M points per branch.
        decoder_mlp: hidden widths of the per-token mapping MLP F -> ... -> decoder_dim.
        decoder_dim: width of the mapped tokens Z (the point features).
        decoder_attention: hidden widths of the 1x1 convs from Z to the M attention rows.
    """

    num_points: int = 2048
    keep_points: int = 1024
    edge_channels: tuple[int, int, int, int] = (64, 64, 128, 256)
    token_dim: int = 256
    encoder_points: tuple[int, int] = (512, 128)
    edge_k: int = 20
    pool_k: tuple[int, int] = (16, 6)
    image_size: int = 224
    image_widths: tuple[int, int, int, int] = (64, 64, 128, 256)
    image_blocks: tuple[int, int, int] = (2, 2, 2)
    image_normalize: bool = False
    fusion_blocks: tuple[str, ...] = SUPERVISED_FUSION
    fusion_skip_from: int = 1
    num_heads: int = 4
    unimodal: bool = False
    decoder_branches: int = 8
    decoder_points: int = 128
    decoder_mlp: tuple[int, ...] = (512, 512, 512)
    decoder_dim: int = 64
    decoder_attention: tuple[int, ...] = (64, 128)

    def __post_init__(self) -> None:
        p1, p2 = self.encoder_points
        if not self.num_points >= p1 >= p2 >= 1:
            raise ValueError(f"need num_points >= encoder_points[0] >= encoder_points[1]; got {self.num_points}, {self.encoder_points}")
        if not 0 <= self.keep_points <= self.num_points:
            raise ValueError(f"keep_points must be in [0, num_points], got {self.keep_points}")
        for k, n, name in ((self.edge_k, p2, "edge_k"), (self.pool_k[0], self.num_points, "pool_k[0]"),
                           (self.pool_k[1], p1, "pool_k[1]")):
            if not 1 <= k <= n:
                raise ValueError(f"{name}={k} must be in [1, {n}] (points at that stage)")
        if self.token_dim % self.num_heads:
            raise ValueError(f"token width {self.token_dim} not divisible by num_heads={self.num_heads}")
        if self.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16 (ResNet stride), got {self.image_size}")
        unknown = set(self.fusion_blocks) - set(FUSION_BLOCKS)
        if unknown or not self.fusion_blocks:
            raise ValueError(f"fusion_blocks must be a non-empty sequence of {FUSION_BLOCKS}, got {self.fusion_blocks}")
        if "skip" in self.fusion_blocks and not 0 <= self.fusion_skip_from < self.fusion_blocks.index("skip"):
            raise ValueError(f"fusion_skip_from={self.fusion_skip_from} must name a block before the first 'skip'")

    @property
    def output_points(self) -> int:
        return self.decoder_branches * self.decoder_points + self.keep_points

    @property
    def image_tokens(self) -> int:
        return (self.image_size // 16) ** 2


@dataclass(frozen=True)
class TrainConfig(_DictMixin):
    """Training hyper-parameters (defaults: the paper's). Each field's help text (its ``metadata``,
    :func:`help_of`) says what it sets; the command line's options are made from them.

    The weak mode's losses: the weighted Chamfer of L_PC (``beta``, ``wcd_squared``), the
    density-aware Chamfer of L_I (``dcd_*``, see ``xmfnet.losses.density_aware_chamfer``) and the
    rendering loss (``render_*``, ``log_sigma``, ``edge_band``: ``xmfnet.losses`` and
    ``xmfnet.render.render_silhouette``; the authors' code's PyTorch3D points renderer is
    "linear", 16 points per pixel, value 0.8).
    """

    mode: str = knob("supervised", "What is trained (xmfnet.config.MODES): the supervised network "
                     "with the L1 Chamfer to the GT, or the weakly supervised one with alternating "
                     "L_PC / L_I steps (paper section 3.2).")
    supervised_dcd: float = knob(0.0, "Supervised mode: add this weight x the density-aware Chamfer "
                                 "(the dcd_* fields' form) to the L1 Chamfer (0: the paper's loss; the "
                                 "CPU demo uses 2: the DCD's terms saturate beyond ~1 / alpha, so it "
                                 "rewards points within the F-score's reach of the surface, "
                                 "docs/RESULTS.md).")
    supervised_fscore: float = knob(0.0, "Supervised mode: add this weight x (1 - a soft "
                                    "F-score@0.001) to the loss (xmfnet.losses.soft_fscore_loss: "
                                    "it pulls the points just outside the F-score's radius; 0: "
                                    "off, the paper's loss).")
    fscore_softness: float = knob(0.25, "Width of the soft F-score's sigmoid, a fraction of its "
                                  "threshold.")
    epochs: int = knob(200, "Epochs to train to, counting those done before a resume.")
    batch_size: int = knob(128, "Per process (GPU) batch; a resumed run keeps it unless changes "
                           "are allowed.")
    lr: float = knob(1e-3, "Adam's learning rate.")
    milestones: tuple[int, ...] = knob((25, 125), "Epochs at which the learning rate is multiplied "
                                       "by gamma (MultiStepLR, stepped once per epoch).")
    gamma: float = knob(0.1, "The learning rate's factor at each milestone.")
    weight_decay: float = knob(0.0, "Adam's weight decay.")
    grad_clip: float | None = knob(None, "Clip gradients to this norm (None: no clipping).")
    amp: str = knob("auto", "Mixed precision: auto = bf16 autocast on GPUs that have it natively "
                    "(compute capability 8.0+: A100, H100), none elsewhere (CPU, V100, T4: try "
                    "fp16); bf16 / fp16 autocast on any device (fp16 with loss scaling; CPUs "
                    "without native half-precision units run both slower than float32).", AMP_MODES)
    recipe: str = knob("paper", "The recipe these values came from (RECIPES; informational).")
    beta: float = knob(0.25, "Weight of the pred -> pseudo-GT term of the weighted Chamfer (eq. 7); "
                       "the pseudo-GT -> pred term gets 1 - beta. 0.25 follows the reference's "
                       "0.75 / 0.25 split, the large weight on covering the (incomplete) pseudo-GT.")
    wcd_squared: bool = knob(False, "Squared distances in the weighted Chamfer (the authors' code).")
    dcd_alpha: float = knob(40.0, "Alpha of the density-aware Chamfer (reference code: 40).")
    dcd_squared: bool = knob(False, "Squared distances inside the DCD's exponential (the DCD "
                             "authors' code) instead of Euclidean ones (the DCD paper's formula).")
    dcd_count_power: float = knob(1.0, "k, the power of the DCD's query counts.")
    dcd_target_weight: float = knob(0.5, "w, the weight of the DCD's target -> prediction term.")
    dcd_size_factor: bool = knob(False, "Scale each DCD term by the size ratio of the clouds.")
    dcd_count_eps: float = knob(0.0, "e, added to the DCD's powered query counts.")
    render_error: str = knob("l1", "The rendering loss: l1 on the LoG edge band (the paper's eq. 8) "
                             "or mse with the authors' code's 11 x 11 LoG threshold mask "
                             "(xmfnet.losses.rendering_loss_mse).")
    render_log_threshold: float = knob(0.02, "The mse rendering loss's LoG mask threshold.")
    render_lambda: float = knob(0.15, "Weight of the rendering loss.")
    render_eps: float = knob(0.4, "Weight of the pixels off the edge band in the rendering loss.")
    render_radius: float = knob(0.025, "Splat radius of the renderer, normalised units "
                                "(xmfnet.render).")
    render_profile: str = knob("smooth", "The splat profile: smooth or linear.")
    render_points_per_pixel: int = knob(0, "Points nearest in depth each pixel composites (0: all).")
    render_value: float = knob(1.0, "The value of a covered pixel.")
    log_sigma: float = knob(1.0, "LoG sigma of the l1 rendering loss, pixels of the render.")
    edge_band: int = knob(2, "Half-width of the l1 rendering loss's edge band, pixels of the render.")
    weak_batch: str = knob("half", "half (L_PC on the mixed batch; L_I on [first half mixed; second "
                           "half original]) or doubled (the authors' code: every step on [mixed "
                           "batch; original batch], 2 x the loader's batch, the rendering term on "
                           "the original half).")
    weak_schedule: str = knob("alternate", "alternate (L_PC on even steps, L_I on odd ones) or passes "
                              "(the authors' code: each epoch a full pass of L_PC steps, then a full "
                              "pass of L_I steps; the data source is asked for epoch 2e, then 2e + 1).")
    render_size: int | None = knob(None, "Render (and compare silhouettes) at this square size "
                                   "instead of the silhouette's own, intrinsics rescaled (None: the "
                                   "input's).")
    resample_in_image_step: bool = knob(True, "Feed resampled partials in the L_I step too (else "
                                        "the originals).")
    weak_steps: str = knob("both", "both (L_PC and L_I steps, the full method) or pc (every step an "
                           "L_PC step: the ablations without the rendering loss; same number of "
                           "steps, no DCD, no renderer).")
    image_distance: str = knob("dcd", "The point term of the L_I step: dcd (density-aware Chamfer, "
                               "the method) or wcd (L_PC's weighted Chamfer: the ablation without "
                               "DCD).")
    init: str = knob("default", "Weight initialisation: PyTorch's defaults (torchvision's for the "
                     "ResNet), or the authors' script's (convolutions N(0, 0.02), BatchNorm "
                     "N(1, 0.02) and bias 0; linear and attention layers keep PyTorch's). Measured "
                     "side by side (docs/XMFNET.md), the defaults did no worse.", INIT_MODES)
    seed: int = knob(0, "Seeds the initialisation, the views and the augmentations (offset by rank).")
    log_every: int = knob(1, "Steps between metrics.jsonl records.")
    save_every: int = knob(10, "Epochs between numbered checkpoints (checkpoints/last.pt is written "
                           "every epoch).")
    checkpoint_every: int = knob(0, "Also write checkpoints/last.pt every N optimizer steps, "
                                 "mid-epoch too (0: at epoch ends only); a preempted or restarted "
                                 "run resumes exactly from it.")

    @property
    def training_mode(self) -> TrainingMode:
        """The mode's object (``MODES``): what its network makes, which objective trains it."""
        return MODES[self.mode]

    @classmethod
    def stored(cls, data: dict[str, Any]) -> dict[str, Any]:
        """A ``to_dict`` read back from a checkpoint, in today's terms: fields added since it was
        written at their defaults (its run had them) and the mode through :func:`canonical_mode`."""
        data = {**cls().to_dict(), **data}
        return {**data, "mode": canonical_mode(data["mode"])}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Build from ``to_dict`` output, also one written by an earlier version (:meth:`stored`);
        lists become tuples, unknown keys raise."""
        return super().from_dict(cls.stored(data))

    def __post_init__(self) -> None:
        # Values that would make a run "finish" without training, or fail after it started
        # (a modulo by save_every at the first epoch's end), are refused here, up front.
        for name in ("epochs", "batch_size", "save_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0, got {self.checkpoint_every}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {tuple(MODES)}, got {self.mode!r}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {self.amp!r}")
        if self.init not in INIT_MODES:
            raise ValueError(f"init must be one of {INIT_MODES}, got {self.init!r}")
        if self.supervised_dcd < 0 or (self.supervised_dcd and not self.training_mode.supervised):
            raise ValueError(f"supervised_dcd must be >= 0, and 0 outside the supervised mode; got "
                             f"{self.supervised_dcd} ({self.mode})")
        if self.supervised_fscore < 0 or (self.supervised_fscore and not self.training_mode.supervised):
            raise ValueError(f"supervised_fscore must be >= 0, and 0 outside the supervised mode; got "
                             f"{self.supervised_fscore} ({self.mode})")
        if not self.fscore_softness > 0:
            raise ValueError(f"fscore_softness must be > 0, got {self.fscore_softness}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"beta must be in [0, 1], got {self.beta}")
        if self.render_error not in ("l1", "mse"):
            raise ValueError(f"render_error must be 'l1' or 'mse', got {self.render_error!r}")
        if self.weak_batch not in ("half", "doubled"):
            raise ValueError(f"weak_batch must be 'half' or 'doubled', got {self.weak_batch!r}")
        if self.weak_steps not in ("both", "pc"):
            raise ValueError(f"weak_steps must be 'both' or 'pc', got {self.weak_steps!r}")
        if self.image_distance not in ("dcd", "wcd"):
            raise ValueError(f"image_distance must be 'dcd' or 'wcd', got {self.image_distance!r}")
        if self.weak_schedule not in ("alternate", "passes"):
            raise ValueError(f"weak_schedule must be 'alternate' or 'passes', got {self.weak_schedule!r}")


@dataclass(frozen=True)
class Recipe:
    """A training recipe: the schedule of each mode and the weak mode's losses, mixup and resampling.

    name: key in ``RECIPES``.
    supervised, weak: ``TrainConfig`` field values of each mode (the rest: the defaults).
    mixup: ``vipcdata.augment.Mixup`` field values of the weak mode.
    resample: the weak mode's further partialisation: "occlusion" (``vipcdata.augment.Resample``,
        the paper's "remove random portions") or "range-image" (``RangeImageResample``, the
        authors' code's).
    """

    name: str
    supervised: tuple[tuple[str, Any], ...]
    weak: tuple[tuple[str, Any], ...]
    mixup: tuple[tuple[str, Any], ...]
    resample: str = "occlusion"

    def train_config(self, mode: str, **overrides: Any) -> TrainConfig:
        """The ``TrainConfig`` of ``mode`` (a key of ``MODES``), with overrides (None skipped)."""
        base = dict(getattr(self, training_mode(mode).name))
        base.update({k: v for k, v in overrides.items() if v is not None})
        return TrainConfig(mode=mode, recipe=self.name, **base)

    def mixup_config(self) -> dict[str, Any]:
        return dict(self.mixup)


RECIPES: dict[str, Recipe] = {
    # The paper (sections 3.2, 4.1): Adam 1e-3 / 10 at epochs 25 and 125, 200 epochs, batch 128, for
    # both modes; weighted Chamfer and DCD on Euclidean distances, the L1 rendering loss on the LoG
    # edge band (lambda 0.15, eps 0.4), mixup with lambda ~ Beta(1, 1) per sample.
    "paper": Recipe(
        name="paper",
        supervised=(("lr", 1e-3), ("milestones", (25, 125)), ("epochs", 200), ("batch_size", 128)),
        weak=(("lr", 1e-3), ("milestones", (25, 125)), ("epochs", 200), ("batch_size", 128)),
        mixup=(("alpha", 1.0),),
    ),
    # The authors' code (github diegovalsesia/XMFnet, train.py and weakly_supervised/train.py),
    # which made the published numbers: their initialisation; supervised at a constant 1e-3 for
    # 161 epochs (range(0, 161); its lower lr never reaches the optimizer); weak at a constant 1e-4
    # for 201 epochs, batch 32 doubled to 64 as [mixed; original], each epoch a full L_PC pass then
    # a full L_I pass, squared distances, DCD with n^-0.5 count weights and 0.75 / 0.25 terms, the
    # squared-error rendering loss (lambda 0.10) with its LoG mask, its renderer's splats (PyTorch3D
    # points: linear weights, 16 per pixel, value 0.8), its range-image resampling and its mixup
    # (one U[0.4, 0.6] lambda per batch, a permutation, FPS subsets, a point shuffle).
    "reference-code": Recipe(
        name="reference-code",
        supervised=(("lr", 1e-3), ("milestones", ()), ("epochs", 161), ("batch_size", 128), ("init", "reference")),
        weak=(("lr", 1e-4), ("milestones", ()), ("epochs", 201), ("batch_size", 32), ("init", "reference"),
              ("weak_batch", "doubled"), ("weak_schedule", "passes"), ("wcd_squared", True), ("beta", 0.25),
              ("dcd_squared", True), ("dcd_alpha", 40.0), ("dcd_count_power", 0.5),
              ("dcd_target_weight", 0.75), ("dcd_size_factor", True), ("dcd_count_eps", 1e-6),
              ("render_error", "mse"), ("render_lambda", 0.10), ("render_eps", 0.4),
              ("render_log_threshold", 0.02), ("render_profile", "linear"), ("render_points_per_pixel", 16),
              ("render_value", 0.8)),
        mixup=(("uniform", (0.4, 0.6)), ("per_batch", True), ("partner", "permutation"),
               ("sampling", "fps"), ("fps_start", "first"), ("shuffle_points", True)),
        resample="range-image",
    ),
}


def _weak(config: XMFnetConfig, points: int) -> XMFnetConfig:
    """The weakly supervised network of a supervised one: 8 fusion blocks, no copy of the
    partial in the output, the decoder alone emitting ``points``."""
    return config.replace(fusion_blocks=WEAK_FUSION, fusion_skip_from=2, keep_points=0,
                          decoder_points=points // config.decoder_branches)


_PAPER = XMFnetConfig()
# The same structure scaled down to run in seconds on a CPU: 512 points in and out,
# 64x64 images (16 tokens), narrower widths, 4 branches.
_SMALL = XMFnetConfig(
    num_points=512,
    keep_points=256,
    edge_channels=(32, 32, 64, 64),
    token_dim=64,
    encoder_points=(128, 32),
    edge_k=16,
    pool_k=(12, 6),
    image_size=64,
    image_widths=(16, 16, 32, 64),
    decoder_branches=4,
    decoder_points=64,
    decoder_mlp=(128, 128, 128),
    decoder_dim=32,
    decoder_attention=(32, 64),
)

# The small network at the protocol's output size, for the CPU demo and study: the 512
# input points are all copied into the output and the 4 decoder branches add 384 points each
# (2048 in all); the weak variant makes all 2048 with its decoder. 64 tokens, not small's 32:
# every decoded point is a convex mix of its branch's per-token points, and 32 anchors for
# 384 points kept them off the surface (docs/RESULTS.md, the decoder's anchors).
_SMALL_2048 = _SMALL.replace(keep_points=512, decoder_points=384, encoder_points=(256, 64))
# The small network at the protocol's sizes in and out, as the paper's network: the whole
# 2048-point partial in, FPS(partial)'s 1024 points kept, 4 x 256 decoder points (the bundled
# pretrained weights, tools/pretrain/pretrain.py). Pooling to the same 256 / 64 points as small-2048 keeps
# its 64 tokens.
_SMALL_2048IN = _SMALL_2048.replace(num_points=2048, keep_points=1024, decoder_points=256)

PRESETS: dict[str, XMFnetConfig] = {
    # The authors' networks, parameter for parameter (10,039,130 and 10,962,266).
    "paper": _PAPER,
    "paper-weak": _weak(_PAPER, 2048),
    "small": _SMALL,
    "small-weak": _weak(_SMALL, 512),
    "small-2048": _SMALL_2048,
    "small-2048-weak": _weak(_SMALL_2048, 2048),
    "small-2048in": _SMALL_2048IN,
    # The weak network makes all 2048 points with its decoder: the paper's layout of 8 branches
    # of 256 points from 128 tokens (docs/RESULTS.md section 5; the study tool is retired, at commit 4042a82).
    "small-2048in-weak": _weak(_SMALL_2048IN.replace(encoder_points=(512, 128), decoder_branches=8), 2048),
}


def preset_name(config: XMFnetConfig) -> str | None:
    """The name of the preset ``config`` is (unimodal or not); None for a network of its own."""
    return next((name for name, cfg in PRESETS.items() if cfg == config.replace(unimodal=False)), None)


def get_config(preset: str = "paper", **overrides: Any) -> XMFnetConfig:
    """Named preset with optional field overrides, e.g. ``get_config("small", unimodal=True)``."""
    if preset not in PRESETS:
        raise KeyError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides) if overrides else PRESETS[preset]
