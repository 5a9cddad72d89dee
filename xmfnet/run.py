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
from collections.abc import Callable
from typing import Any

import torch

from vipcdata.loaders import StreamConfig, make_loader
from vipcdata.pairs import PairConfig
from vipcdata.sensors import SENSOR_CHOICES
from vipcdata.storage.fetch import FOREIGN_HELP, ReadConfig
from vipcdata.streaming.source import SourceError, open_stream, read_config

from .config import RECIPES, TrainConfig, XMFnetConfig, default_of, get_config, help_of, knob
from .evaluate import EvalSpec
from .modes import training_mode
from .train import DataSource, Trainer
from .train_state import ResumeMismatch

# View pairings of the loaders: random or aligned image views; the "reference" ones also copy the
# authors' preprocessing (vipcdata.pairs.PairConfig.reference).
PAIRINGS = ("random", "aligned", "reference", "reference-aligned")
SILHOUETTE_SOURCES = ("render", "threshold")
SENSOR_NOISE = ("fixed", "per-epoch")
ON_CORRUPT = ("fail", "skip")


class SpecError(ValueError):
    """A run that cannot be built as described; ``field`` names the ``RunSpec`` field at fault
    (``"shards"``, ``"batch_size"``, ``"init_from"``, a ``TrainConfig`` field, ``"resume"`` for a
    checkpoint that cannot be continued, ...), or is None when it is fields together: then
    ``names`` lists them, written ``{name}`` in ``message``, so that :meth:`worded` can call them
    as the caller knows them (the command line: by their options)."""

    def __init__(self, message: str, field: str | None = None, *, names: tuple[str, ...] = ()):
        self.template, self.field, self.names = message, field, names
        super().__init__(self.worded(str))

    def worded(self, name: Callable[[str], str]) -> str:
        """The message with each of ``names`` written as ``name(field)``."""
        return self.template.format(**{n: name(n) for n in self.names}) if self.names else self.template


@dataclass(frozen=True)
class DataSpec:
    """Where the pairs come from and how they are made (each field's help: :func:`help_of`).

    shards is None for a run given its batches (:func:`build`'s ``batches``); val_shards None: no
    validation.
    """

    shards: str | None = knob(None, "A split manifest (<split>.json) or a folder holding one (the "
                              "split is chosen by --split), as a local path or a URL: file://, "
                              "http(s)://, s3://, gs://, ... (fsspec backends: the s3, gcs, azure "
                              "extras); or shard URLs (a brace pattern; streamed in resampled mode, "
                              "training only).")
    split: str = knob("train", "The split of --shards.")
    val_shards: str | None = knob(None, "Validation shards (same forms); evaluated every "
                                  "--val-every epochs.")
    val_split: str = knob(default_of(EvalSpec, "split"), "The split of --val-shards.")
    categories: tuple[str, ...] = knob((), "Keep only these categories (names or synset ids), e.g. "
                                       "airplane,chair (default: all).")
    pairing: str = knob("random", "View pairing: random or aligned image views; 'reference' also "
                        "copies the reference preprocessing (the partial repeated to 3,500 points, "
                        "FPS from index 0 to the network's input), 'reference-aligned' that with "
                        "aligned views (the authors' view_align=True).", PAIRINGS)
    realism: str = knob("none", "Image perturbations, comma separated: lighting, backgrounds, solid, "
                        "occluders, calibration (cameras of the rendering loss), all, none.")
    backgrounds_dir: str | None = knob(None, "With --realism backgrounds: random crops of these "
                                       "images instead of procedural textures.")
    silhouette_source: str = knob("render", "Silhouettes of the rendering loss: the stored (rendered) "
                                  "ones, or the image binarised as in the paper (wrong once "
                                  "backgrounds or occluders are on).", SILHOUETTE_SOURCES)
    sensor: str = knob("none", "Partials as a depth sensor measures them, from the shards' depth maps "
                       "(`vipc shard --depth` of a clean `vipc generate` tree): none (the stored "
                       f"partials), {', '.join(SENSOR_CHOICES[1:])}, or a JSON file of "
                       "vipcdata.sensors.SensorModel fields.")
    sensor_noise: str = knob("fixed", "With --sensor: fixed = the noise `vipc generate --sensor` draws "
                             "(the same partials as a --sensor tree, every epoch), per-epoch = fresh "
                             "noise each time a pair is drawn (an augmentation). Validation always "
                             "uses fixed.", SENSOR_NOISE)
    steps_per_epoch: int = knob(0, "Batches per epoch for manifest-less shard URLs (an error with a "
                                "manifest).")
    workers: int = knob(2, "Loader processes (per loader).")
    on_corrupt: str = knob("fail", "A shard whose bytes differ from the manifest (size, sha256), "
                           "truncated or missing: stop with one line naming it, or skip it (a "
                           "warning, and a skipped_shard record with the pairs lost in metrics.jsonl; "
                           "every rank keeps the manifest's batch count).", ON_CORRUPT)
    cache_dir: str | None = knob(None, "Keep remote shards here once verified: later epochs and runs "
                                 "read them locally.")
    cache_gb: float = knob(default_of(ReadConfig, "cache_bytes") / 1e9,
                           "With --cache-dir: the most it holds, in GB (least recently used shards "
                           "are removed first).")
    allow_foreign_shards: bool = knob(default_of(ReadConfig, "allow_foreign_shards"), FOREIGN_HELP)


@dataclass(frozen=True)
class ModelSpec:
    """The network and its starting weights. ``config``: a network of its own instead of the
    preset's (the preset is then ignored). init_from and image_weights are ignored when resuming;
    the initialisation is ``TrainConfig.init`` (``RecipeSpec.options``)."""

    preset: str = knob("paper", "The network: paper (the authors' supervised network), small (the "
                       "same structure scaled down for CPUs: 512 points in and out), small-2048 "
                       "(small with the protocol's 2048 output points) or small-2048in (2048 in and "
                       "out, the bundled weights' network); the weak mode trains their weakly "
                       "supervised networks (-weak).")
    config: XMFnetConfig | None = None
    unimodal: bool = knob(False, "The ablation without the image branch.")
    init_from: str | None = knob(None, "Start from these weights: a checkpoint of ours or the "
                                 "authors' (detected); fresh optimizer and schedule. Ignored when "
                                 "resuming.")
    image_weights: str | None = knob(None, "A torchvision resnet18 state dict for the image encoder.")


@dataclass(frozen=True)
class RecipeSpec:
    """What is optimised: the mode, the recipe (``xmfnet.config.RECIPES``: the schedule and the weak
    mode's losses, mixup and resampling) and ``options``, ``TrainConfig`` fields over the recipe's
    values (a mapping or (name, value) pairs, kept as sorted pairs; None values are skipped): the
    epochs, batch size, learning rate, seed, AMP, checkpoint cadence, loss weights of a run."""

    mode: str = knob(default_of(TrainConfig, "mode"), help_of(TrainConfig, "mode"))
    name: str = knob(default_of(TrainConfig, "recipe"), "Schedule and weak-mode losses: the paper's, "
                     "or the authors' code's (which made the published numbers); docs/XMFNET.md "
                     "lists both.")
    mixup: bool = knob(True, "The weak mode's mixup (False: samples pass unmixed, an ablation).")
    options: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", tuple(sorted(dict(self.options).items())))


@dataclass(frozen=True)
class LoopSpec:
    """How and where it runs (how long, how fast and with which seed: ``RecipeSpec.options``);
    ``out=None`` writes nothing."""

    out: str | os.PathLike | None = knob(None, "Run folder: checkpoints/, metrics.jsonl, curves.png.")
    max_steps: int = knob(0, "Stop (with a checkpoint) after N optimizer steps (0: no limit).")
    val_every: int = knob(1, "Epochs between validations on the validation shards (the last epoch "
                          "is always validated).")
    device: str | None = knob(None, "cpu, cuda, cuda:1 (default: cuda when present, the local "
                              "rank's under torchrun).")
    resume: bool = knob(True, "Continue from OUT/checkpoints/last.pt when it exists (with the same "
                        "options).")
    allow_changes: bool = knob(False, "Resume although options differ from the checkpoint's: the new "
                               "ones apply from its step on, recorded in metrics.jsonl.")
    progress: bool = knob(True, "A progress bar on rank 0.")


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
        return training_mode(self.recipe.mode).preset(self.model.preset)

    def model_config(self) -> XMFnetConfig:
        """The network trained."""
        cfg = self.model.config if self.model.config is not None else get_config(self.preset)
        return cfg.replace(unimodal=True) if self.model.unimodal else cfg

    def train_config(self) -> TrainConfig:
        """The recipe's ``TrainConfig`` for the mode with ``recipe.options`` over it (None keeps
        the recipe's value): the one home of the batch size and the epoch count.

        Raises:
            SpecError: naming the ``TrainConfig`` field a value is refused for.
        """
        options = dict(self.recipe.options)
        for name in options:
            if name not in TrainConfig.__dataclass_fields__ or name in ("mode", "recipe"):
                raise SpecError(f"{name}: not a TrainConfig option (mode and recipe are the "
                                "RecipeSpec's own)", None)
        try:
            return RECIPES[self.recipe.name].train_config(self.recipe.mode, **options)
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


def eval_loader(data: DataSpec, model_config: XMFnetConfig, *, batch_size: int,
                seed: int = default_of(EvalSpec, "seed"),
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
    if not training_mode(spec.recipe.mode).augments:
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
        every ``val_every`` epochs and after the last when there is validation data. Returns the
        last epoch's mean losses."""
        val = self.val_loader
        return self.trainer.fit(self.epoch_data, epochs, max_steps=self.spec.loop.max_steps or None,
                                val_data=(lambda epoch: val) if val is not None else None,
                                val_every=self.spec.loop.val_every)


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
    from .image_encoder import load_resnet18_weights

    m, data, loop = spec.model, spec.data, spec.loop
    model_cfg, train_cfg = spec.model_config(), spec.train_config()
    if m.image_weights and m.init_from:
        raise SpecError("{image_weights} and {init_from} both set the image encoder: {init_from}'s "
                        "checkpoint has one already; give one of them", names=("image_weights", "init_from"))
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


def ignored_options(data: DataSpec, cameras_used: bool) -> list[str]:
    """What the data options set but change nothing in this run: a background folder without
    backgrounds, calibration and the silhouettes where no camera is used (no rendering loss),
    sensor noise without a sensor. Unknown realism names are the run's error, not listed here."""
    names = {n.strip() for n in data.realism.split(",")}
    found = []
    if data.backgrounds_dir and not names & {"backgrounds", "all"}:
        found.append("--backgrounds-dir is ignored without backgrounds in --realism")
    if "calibration" in names and not cameras_used:
        found.append("--realism calibration is ignored here: it perturbs the cameras of the weakly "
                     "supervised rendering loss, which this run does not use")
    if data.sensor_noise != default_of(DataSpec, "sensor_noise") and data.sensor == "none":
        found.append("--sensor-noise is ignored without --sensor")
    if data.silhouette_source != default_of(DataSpec, "silhouette_source") and not cameras_used:
        found.append("--silhouette-source is ignored in supervised mode (no rendering loss)")
    return found
