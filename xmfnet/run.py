"""A training run from one description: a :class:`RunSpec` (data, model, recipe, loop) turned into
loaders and a :class:`~xmfnet.train.Trainer`, resumed or initialised, and trained.

The command line (``xmfnet train``), the study tools and the tests all describe runs as
``RunSpec`` s; :func:`build` is the one place that opens training streams and constructs trainers.
Every value has one home here: the batch size and the epoch count are the ``TrainConfig``'s
(resolved from the recipe and the loop's overrides once, in :meth:`RunSpec.train_config`; the
stream is asked for that batch, ``fit`` runs to that epoch), and the pairs' point count and image
size come from the network by :func:`pair_config`.

Refusals are :class:`SpecError` s naming the ``RunSpec`` field at fault, so the command line
reports each against its own option.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from vipcdata.loaders import StreamConfig, make_loader
from vipcdata.pairs import PairConfig
from vipcdata.storage.fetch import ReadConfig
from vipcdata.streaming.source import SourceError, open_stream, read_config

from .config import RECIPES, TrainConfig, XMFnetConfig, get_config, weak_preset
from .train import DataSource, ResumeMismatch, Trainer

# View pairings of the loaders: random or aligned image views; the "reference" ones also copy the
# authors' preprocessing (vipcdata.pairs.PairConfig.reference).
PAIRINGS = ("random", "aligned", "reference", "reference-aligned")
SILHOUETTE_SOURCES = ("render", "threshold")
SENSOR_NOISE = ("fixed", "per-epoch")
ON_CORRUPT = ("fail", "skip")


class SpecError(ValueError):
    """A run that cannot be built as described; ``field`` names the ``RunSpec`` field at fault
    (``"shards"``, ``"batch_size"``, ``"init_from"``, a ``TrainConfig`` field, ``"resume"`` for a
    checkpoint that cannot be continued, ...), or is None when it is the fields together."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class DataSpec:
    """Where the pairs come from and how they are made.

    shards, split: a split manifest, a folder holding ``<split>.json``, a URL of either, or shard
        URLs (a brace pattern: streamed in resampled mode, with ``steps_per_epoch`` batches);
        None for a run given its batches (:func:`build`'s ``batches``).
    val_shards, val_split: validation data (same forms), scored every epoch; None: none.
    categories: keep only these (names or synset ids; empty: all).
    pairing: one of ``PAIRINGS``.
    realism: image perturbations, comma separated (``vipcdata.streaming.realism``), with
        ``backgrounds_dir`` for real background crops; silhouette_source: the rendering loss's
        silhouettes, "render" (stored) or "threshold" (the image binarised, as in the paper).
    sensor, sensor_noise: partials as a depth sensor measures them (``vipcdata.sensors``; "none":
        the stored partials), with the generation's noise ("fixed") or fresh noise each draw.
    steps_per_epoch: batches per epoch for shard URLs without a manifest (0 with a manifest).
    workers: loader processes per loader.
    on_corrupt: "fail" (stop) or "skip" (warn, log and go on) on a shard that differs from its
        manifest; cache_dir, cache_gb: a local cache of verified remote shards and its size.
    allow_foreign_shards: let a manifest name shards outside its own folder (other hosts,
        absolute paths, ``pipe:`` commands; ``vipcdata.storage.fetch.shard_location``).
    """

    shards: str | None = None
    split: str = "train"
    val_shards: str | None = None
    val_split: str = "test"
    categories: tuple[str, ...] = ()
    pairing: str = "random"
    realism: str = "none"
    backgrounds_dir: str | None = None
    silhouette_source: str = "render"
    sensor: str = "none"
    sensor_noise: str = "fixed"
    steps_per_epoch: int = 0
    workers: int = 2
    on_corrupt: str = "fail"
    cache_dir: str | None = None
    cache_gb: float = 50.0
    allow_foreign_shards: bool = ReadConfig.allow_foreign_shards


@dataclass(frozen=True)
class ModelSpec:
    """The network and its starting weights.

    preset: a supervised preset of ``xmfnet.config.PRESETS``; a weak run trains its weak network
        (``weak_preset``). config: a network of its own instead (the preset is then ignored).
    unimodal: drop the image branch.
    init: weight initialisation, "default" or "reference" (None: the recipe's).
    init_from: start from these weights (a checkpoint of ours or the authors'); image_weights: a
        torchvision resnet18 state dict for the image encoder. Both are ignored when resuming.
    """

    preset: str = "paper"
    config: XMFnetConfig | None = None
    unimodal: bool = False
    init: str | None = None
    init_from: str | None = None
    image_weights: str | None = None


@dataclass(frozen=True)
class RecipeSpec:
    """What is optimised.

    mode: "supervised" or "weak" (``xmfnet.config.MODES``).
    name: a key of ``xmfnet.config.RECIPES``: the schedule and the weak mode's losses, mixup and
        resampling.
    dcd_weight: supervised mode: the density-aware Chamfer's weight added to the L1 Chamfer.
    mixup: the weak mode's mixup (False: samples pass unmixed, an ablation).
    options: further ``TrainConfig`` fields as (name, value) pairs (ablations of the losses;
        not the fields the loop and the model set).
    """

    mode: str = "supervised"
    name: str = "paper"
    dcd_weight: float = 0.0
    mixup: bool = True
    options: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class LoopSpec:
    """How long, how and where it runs.

    out: run folder (``checkpoints/``, ``metrics.jsonl``, ``curves.png``); None writes nothing.
    epochs, batch_size, lr, milestones: None keeps the recipe's; batch_size is per process.
    max_steps: stop (with a checkpoint) after this many optimizer steps (0: no limit).
    save_every: epochs between numbered checkpoints; checkpoint_every: also ``last.pt`` every
        this many steps (0: at epoch ends only).
    device: "cpu", "cuda", "cuda:1" (None: cuda when present, the local rank's under torchrun).
    amp: mixed precision (``xmfnet.config.AMP_MODES``). seed: initialisation, views, augmentations.
    resume: continue from ``out/checkpoints/last.pt`` when it exists; allow_changes: also when
        options differ from the checkpoint's (the new ones apply from its step on).
    progress: a progress bar on rank 0.
    """

    out: str | os.PathLike | None = None
    epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    milestones: tuple[int, ...] | None = None
    max_steps: int = 0
    save_every: int = 10
    checkpoint_every: int = 0
    device: str | None = None
    amp: str = "auto"
    seed: int = 0
    resume: bool = True
    allow_changes: bool = False
    progress: bool = True


@dataclass(frozen=True)
class RunSpec:
    """One training run: :class:`DataSpec`, :class:`ModelSpec`, :class:`RecipeSpec`, :class:`LoopSpec`."""

    data: DataSpec = field(default_factory=DataSpec)
    model: ModelSpec = field(default_factory=ModelSpec)
    recipe: RecipeSpec = field(default_factory=RecipeSpec)
    loop: LoopSpec = field(default_factory=LoopSpec)

    @property
    def preset(self) -> str | None:
        """The preset of the network trained (a weak run's weak one); None for a ``config``."""
        if self.model.config is not None:
            return None
        return weak_preset(self.model.preset) if self.recipe.mode == "weak" else self.model.preset

    def model_config(self) -> XMFnetConfig:
        """The network trained."""
        cfg = self.model.config if self.model.config is not None else get_config(self.preset)
        return cfg.replace(unimodal=True) if self.model.unimodal else cfg

    def train_config(self) -> TrainConfig:
        """The recipe's ``TrainConfig`` for the mode with the model's and the loop's overrides
        (None keeps the recipe's value): the one home of the batch size and the epoch count.

        Raises:
            SpecError: naming the ``TrainConfig`` field a value is refused for.
        """
        m, loop = self.model, self.loop
        try:
            return RECIPES[self.recipe.name].train_config(
                self.recipe.mode, epochs=loop.epochs, batch_size=loop.batch_size, lr=loop.lr,
                milestones=loop.milestones, amp=loop.amp, seed=loop.seed, save_every=loop.save_every,
                init=m.init, supervised_dcd=self.recipe.dcd_weight or None,
                checkpoint_every=loop.checkpoint_every, **dict(self.recipe.options))
        except ValueError as e:  # the config's messages start with the field's name
            name = str(e).split(" ", 1)[0]
            raise SpecError(str(e), name if name in TrainConfig.__dataclass_fields__ else None) from None


def pair_config(model_config: XMFnetConfig, pairing: str = "random", sensor: str = "none",
                sensor_noise: str = "fixed", stored_points: int = 0) -> PairConfig:
    """The loaders' pairing for a network: its input point count and image size, the view
    ``pairing`` (one of ``PAIRINGS``), sensor partials (``vipcdata.sensors.sensor_model``'s
    names), and with ``stored_points`` > 0 the batches' ``partial_stored`` at that count (the
    evaluation's do-nothing row).

    Raises:
        SpecError: on "sensor" for an unknown sensor.
    """
    from vipcdata.sensors import sensor_model

    try:
        partials = dict(sensor=sensor_model(sensor), sensor_noise=sensor_noise)
    except ValueError as e:
        raise SpecError(str(e), "sensor") from None
    partials["stored_partial_points"] = stored_points
    if pairing in ("reference", "reference-aligned"):
        # The reference's 3,500-point padded partials; the model reduces them to num_points by
        # FPS, as the authors' training script does before its network.
        return PairConfig.reference(image_size=model_config.image_size,
                                    policy="aligned" if pairing == "reference-aligned" else "random",
                                    **partials)
    return PairConfig(policy=pairing, points=model_config.num_points, image_size=model_config.image_size,
                      **partials)


def realism(data: DataSpec, silhouettes: bool = True) -> tuple:
    """The batch transforms of ``data.realism`` (and the thresholded silhouette of
    ``silhouette_source="threshold"`` when ``silhouettes``).

    Raises:
        SpecError: on "realism" for an unknown name.
    """
    from vipcdata.streaming.realism import ThresholdSilhouette, realism_transforms

    try:
        transforms = realism_transforms(data.realism, data.backgrounds_dir)
    except ValueError as e:
        raise SpecError(str(e), "realism") from None
    if silhouettes and data.silhouette_source == "threshold":
        transforms += (ThresholdSilhouette(),)
    return transforms


def _stream(data: DataSpec, source_field: str, split: str, stream: StreamConfig):
    """``open_stream`` with the reading options of ``data``, its refusals as SpecErrors."""
    try:
        read = read_config(data.cache_dir, data.cache_gb, data.allow_foreign_shards)
        return open_stream(getattr(data, source_field), split, dataclasses.replace(
            stream, categories=data.categories, read=read,
            errors="warn" if data.on_corrupt == "skip" else "raise"))
    except SourceError as e:
        where = {"source": source_field, "epoch_batches": "steps_per_epoch", "cache_size": "cache_gb"}
        raise SpecError(str(e), where.get(e.argument)) from None


def eval_loader(data: DataSpec, model_config: XMFnetConfig, *, batch_size: int, seed: int = 0,
                device: str | torch.device | None = None, stored_points: int = 0):
    """A loader of ``data.shards``' ``data.split`` for scoring ``model_config``'s network: every
    pair once, in order, with ``data``'s pairing, sensor (its fixed noise) and realism (seeded, the
    same perturbations for every model).

    Raises:
        SpecError: naming the field at fault.
    """
    pairs = pair_config(model_config, data.pairing, data.sensor, stored_points=stored_points)
    stream = _stream(data, "shards", data.split, StreamConfig(
        batch_size=batch_size, mode="once", seed=seed, pairs=pairs, shuffle=False,
        transforms=realism(data, silhouettes=False)))
    return make_loader(stream, num_workers=data.workers, device=device)


def _unmixed(batch: dict, generator: torch.Generator) -> dict:
    """The weak mode's mixup turned off: the samples pass as they are."""
    return batch


def _augmentations(spec: RunSpec, model_config: XMFnetConfig):
    """(resample, mixup) of a weak run's recipe; (None, None) in supervised mode."""
    if spec.recipe.mode != "weak":
        return None, None
    from vipcdata.augment import Mixup, RangeImageResample, Resample

    recipe = RECIPES[spec.recipe.name]
    resample = RangeImageResample(points=model_config.num_points) if recipe.resample == "range-image" \
        else Resample()
    return resample, Mixup(**recipe.mixup_config()) if spec.recipe.mixup else _unmixed


@dataclass
class Run:
    """A built run: its trainer and loaders, and how it started.

    resumed_from: the checkpoint it continues (None: a fresh start); changes: the options that
    differ from that checkpoint's (accepted by ``allow_changes``); init_info: the checkpoint
    information of ``init_from`` weights (``xmfnet.checkpoints.load_any``), None otherwise.
    """

    spec: RunSpec
    trainer: Trainer
    loader: Any
    val_loader: Any = None
    resumed_from: Path | None = None
    changes: list[str] = field(default_factory=list)
    init_info: dict[str, Any] | None = None

    def epoch_data(self, epoch: int):
        """The training loader set to ``epoch``, past the batches a resumed epoch consumed (given
        batches as they are: the trainer skips what a resumed epoch consumed)."""
        trainer = self.trainer
        if not hasattr(self.loader, "set_epoch"):
            return self.loader(epoch) if callable(self.loader) else self.loader
        self.loader.set_epoch(epoch, trainer.batch_in_epoch if epoch == trainer.data_epoch else 0)
        return self.loader

    def fit(self, epochs: int | None = None) -> dict[str, float]:
        """Train to ``epochs`` (default: the config's) or the loop's ``max_steps``, validating
        every epoch when there is validation data. Returns the last epoch's mean losses."""
        val = self.val_loader
        return self.trainer.fit(self.epoch_data, epochs, max_steps=self.spec.loop.max_steps or None,
                                val_data=(lambda epoch: val) if val is not None else None)


def _loaders(spec: RunSpec, model_cfg: XMFnetConfig, train_cfg: TrainConfig, pairs: PairConfig,
             device: torch.device):
    """The training loader (``exact`` epochs of the config's batch) and the validation one (every
    pair once; None without ``val_shards``) of ``spec.data``."""
    data = spec.data
    if not data.shards:
        raise SpecError("no training shards given", "shards")
    stream = _stream(data, "shards", data.split, StreamConfig(
        batch_size=train_cfg.batch_size, mode="exact", seed=train_cfg.seed, pairs=pairs,
        epoch_batches=data.steps_per_epoch, transforms=realism(data)))
    if stream.config.mode == "exact" and stream.batches_per_epoch == 0:
        pairs_total = sum(s.pairs for s in stream.shards)
        processes = f" x {stream.world_size} processes" if stream.world_size > 1 else ""
        fix = (f"give a batch size of at most {pairs_total // stream.world_size}"
               if pairs_total >= stream.world_size else "use fewer processes or more data")
        raise SpecError(f"{pairs_total} training pairs make no full batch of {train_cfg.batch_size}"
                        f"{processes}: an epoch would train nothing; {fix}", "batch_size")
    loader = make_loader(stream, num_workers=data.workers, device=device)
    val_loader = None
    if data.val_shards:
        val = _stream(data, "val_shards", data.val_split, StreamConfig(
            batch_size=train_cfg.batch_size, mode="once", seed=train_cfg.seed, shuffle=False,
            pairs=pair_config(model_cfg, data.pairing, data.sensor)))
        val_loader = make_loader(val, num_workers=data.workers, device=device)
    return loader, val_loader


def build(spec: RunSpec, batches: DataSource | None = None) -> Run:
    """The loaders and the trainer of ``spec``, resumed from ``out/checkpoints/last.pt`` (rank 0
    decides and reads: only it writes checkpoints) or started from ``init_from`` /
    ``image_weights``. Collective under torchrun: every rank builds the same run.

    ``batches`` (an iterable of contract batches, or ``epoch -> iterable``) trains on those
    instead of a stream of ``spec.data.shards`` (synthetic data: tests, step timings).

    Raises:
        SpecError: naming the field at fault.
    """
    from .checkpoints import CheckpointError
    from .distributed import init_distributed
    from .nn import load_resnet18_weights

    m, data, loop = spec.model, spec.data, spec.loop
    model_cfg, train_cfg = spec.model_config(), spec.train_config()
    if m.image_weights and m.init_from:
        raise SpecError("image_weights and init_from both set the image encoder: init_from's "
                        "checkpoint has one already; give one of them")
    if m.unimodal and m.image_weights:
        raise SpecError("a unimodal network has no image encoder", "image_weights")
    pairs = pair_config(model_cfg, data.pairing, data.sensor, data.sensor_noise)
    resample, mixup = _augmentations(spec, model_cfg)
    try:  # the process's device, known before the loaders: they convert batches there
        device = init_distributed(loop.device).device
    except ValueError as e:
        raise SpecError(str(e), "device") from None
    if batches is not None:
        loader, val_loader = batches, None
    else:
        loader, val_loader = _loaders(spec, model_cfg, train_cfg, pairs, device)

    trainer = Trainer(model_cfg, train_cfg, loop.out, resample=resample, mixup=mixup, device=device,
                      progress=loop.progress)
    run = Run(spec, trainer, loader, val_loader)
    last = trainer.checkpoint_dir / "last.pt" if trainer.checkpoint_dir is not None else None
    if loop.resume and last is not None and trainer.checkpoint_exists(last):
        try:
            run.changes = trainer.load_checkpoint(last, allow_changes=loop.allow_changes)
        except (ResumeMismatch, CheckpointError) as e:
            raise SpecError(str(e), "resume") from None
        run.resumed_from = last
    elif m.init_from:
        try:
            run.init_info = trainer.init_from(m.init_from)
        except CheckpointError as e:
            raise SpecError(str(e), "init_from") from None
    elif m.image_weights:
        try:
            load_resnet18_weights(trainer.model, m.image_weights)
        except (RuntimeError, ValueError, TypeError, EOFError, pickle.UnpicklingError) as e:
            first = str(e).strip().splitlines()[0]
            raise SpecError(f"{m.image_weights}: not a resnet18 state dict for this model's image "
                            f"encoder ({first})", "image_weights") from None
    return run


def run_training(spec: RunSpec, batches: DataSource | None = None) -> Run:
    """:func:`build` the run and :meth:`Run.fit` it; returns the run (its trainer holds the
    model, counters and logs)."""
    run = build(spec, batches)
    run.fit()
    return run
