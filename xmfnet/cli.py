"""`xmfnet`: train, evaluate and use the model; a thin layer over xmfnet and vipcdata.loaders."""

from __future__ import annotations

import contextlib
import json
import pickle
from pathlib import Path

import click

from . import pretrained
from .config import PRESETS
from .evaluate import GT_CHOICES

SHARD_HELP = ("A split manifest (<split>.json) or a folder holding one (the split is chosen by "
              "--split), as a local path or a URL: file://, http(s)://, s3://, gs://, ... "
              "(fsspec backends: the s3, gcs, azure extras); or shard URLs (a brace pattern; "
              "streamed in resampled mode, training only).")


def _manifest_or_urls(shards: str, split: str, param: str = "--shards"):
    """vipcdata.storage.fetch.resolve_source with its error as a usage error on ``param``."""
    from vipcdata.storage.fetch import resolve_source

    try:
        source = resolve_source(shards, split)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint=param) from None
    return (source, None) if isinstance(source, str) else (None, source)


def reading_options(fn):
    """``--on-corrupt``, ``--cache-dir``, ``--cache-size`` (vipcdata.storage.fetch)."""
    fn = click.option("--cache-size", default=50.0, show_default=True, type=float,
                      help="With --cache-dir: the most it holds, in GB (least recently used "
                           "shards are removed first).")(fn)
    fn = click.option("--cache-dir", type=click.Path(file_okay=False),
                      help="Keep remote shards here once verified: later epochs and runs read "
                           "them locally.")(fn)
    return click.option("--on-corrupt", default="fail", show_default=True,
                        type=click.Choice(["fail", "skip"]),
                        help="A shard whose bytes differ from the manifest (size, sha256), "
                             "truncated or missing: stop with one line naming it, or skip it "
                             "(a warning, and a skipped_shard record with the pairs lost in "
                             "metrics.jsonl; every rank keeps the manifest's batch count).")(fn)


def _read_config(cache_dir, cache_size: float):
    from vipcdata.storage.fetch import ReadConfig

    if cache_size <= 0:
        raise click.BadParameter("must be > 0", param_hint="--cache-size")
    return ReadConfig(cache_dir=cache_dir, cache_bytes=int(cache_size * 1e9))


def _stream(shards: str, split: str, *, batch_size: int, mode: str, seed: int, pairs,
            categories: tuple[str, ...] = (), shuffle: bool = True, epoch_batches: int = 0,
            transforms: tuple = (), param: str = "--shards", on_corrupt: str = "fail",
            read=None):
    from vipcdata.loaders import ShardStream, StreamConfig
    from vipcdata.storage.errors import ShardError
    from vipcdata.storage.fetch import ReadConfig

    manifest, urls = _manifest_or_urls(shards, split, param)
    if manifest is not None and epoch_batches:
        raise click.UsageError("--steps-per-epoch is for shard URLs without a manifest; with a "
                               "manifest an epoch is one pass over its pairs")
    if urls is not None and mode == "once":
        raise click.BadParameter(f"{shards!r} names shard files without a manifest: reading "
                                 "each pair once needs the counts of the manifest "
                                 "(<split>.json; a local path or a URL)", param_hint=param)
    if urls is not None and mode != "resampled":
        mode = "resampled"
        if not epoch_batches:
            raise click.UsageError("shard URLs without a manifest stream endlessly: give "
                                   "--steps-per-epoch, or pass the manifest")
    cfg = StreamConfig(batch_size=batch_size, mode=mode, seed=seed, pairs=pairs,
                       shuffle=shuffle, epoch_batches=epoch_batches, categories=categories,
                       transforms=transforms, read=read or ReadConfig(),
                       errors="warn" if on_corrupt == "skip" else "raise")
    try:
        return ShardStream(manifest or urls, cfg)
    except ShardError as e:  # a manifest unreadable, missing, not ours
        raise click.BadParameter(str(e), param_hint=param) from None
    except ValueError as e:
        raise click.UsageError(str(e)) from None


PAIRINGS = ("random", "aligned", "reference", "reference-aligned")
PAIRING_HELP = ("View pairing: random or aligned image views; 'reference' also copies the "
                "reference preprocessing (the partial repeated to 3,500 points, FPS from index 0 "
                "to the network's input), 'reference-aligned' that with aligned views (the "
                "authors' view_align=True).")


def _pairs(model_config, pairing: str, sensor: str = "none", sensor_noise: str = "fixed",
           stored_points: int = 0):
    """The PairConfig of a --pairing; ``stored_points`` > 0 also makes the batches'
    ``partial_stored`` (evaluation's do-nothing row)."""
    from vipcdata.pairs import PairConfig
    from vipcdata.sensors import sensor_model

    try:
        partials = dict(sensor=sensor_model(sensor), sensor_noise=sensor_noise)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--sensor") from None
    partials["stored_partial_points"] = stored_points
    if pairing in ("reference", "reference-aligned"):
        # The reference's 3,500-point padded partials; the model reduces them to num_points by
        # FPS, as the authors' training script does before its network.
        return PairConfig.reference(image_size=model_config.image_size,
                                    policy="aligned" if pairing == "reference-aligned" else "random",
                                    **partials)
    return PairConfig(policy=pairing, points=model_config.num_points,
                      image_size=model_config.image_size, **partials)


CHECKPOINT_HELP = ("A checkpoint file (ours or the authors'), or the name of a bundled pretrained "
                   f"model: {', '.join(pretrained.names())} (xmfnet/pretrained).")

SENSOR_HELP = ("Partials as a depth sensor measures them, from the shards' depth maps (`vipc "
               "shard --depth` of a clean `vipc generate` tree): none (the stored partials), "
               "kinect-like, realsense-like, or a JSON file of vipcdata.sensors.SensorModel "
               "fields.")


def realism_options(fn):
    """``--realism`` and ``--backgrounds-dir`` (vipcdata.streaming.realism)."""
    fn = click.option("--backgrounds-dir", type=click.Path(exists=True, file_okay=False),
                      help="With --realism backgrounds: random crops of these images instead "
                           "of procedural textures.")(fn)
    return click.option("--realism", default="none", show_default=True,
                        help="Image perturbations, comma separated: lighting, backgrounds, "
                             "solid, occluders, calibration (cameras of the rendering loss), "
                             "all, none.")(fn)


def _realism(spec: str, folder, silhouette_source: str = "render") -> tuple:
    from vipcdata.streaming.realism import ThresholdSilhouette, realism_transforms

    try:
        transforms = realism_transforms(spec, folder)
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--realism") from None
    if silhouette_source == "threshold":
        transforms += (ThresholdSilhouette(),)
    return transforms


def _warn_ignored_realism(spec: str, folder, cameras_used: bool) -> None:
    """Warn about realism options that would change nothing: --backgrounds-dir without
    backgrounds, and calibration (it perturbs the rendering loss's cameras) where no camera is
    used. An unknown name is left to _realism's error."""
    names = {n.strip() for n in spec.split(",")}
    if folder and not names & {"backgrounds", "all"}:
        warn("--backgrounds-dir is ignored without backgrounds in --realism")
    if "calibration" in names and not cameras_used:
        warn("--realism calibration is ignored here: it perturbs the cameras of the weakly "
             "supervised rendering loss, which this run does not use")


def _categories(text: str | None) -> tuple[str, ...]:
    from vipcdata.storage.tree import resolve_categories

    if not text:
        return ()
    try:
        return tuple(sorted(resolve_categories(text.split(","))))
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--categories") from None


def _ints(text: str, name: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(f"expected integers separated by commas, got {text!r}",
                                 param_hint=name) from None


# TrainConfig fields set by an option of `xmfnet train`: a ValueError of the config that names
# one of them becomes a usage error naming the option.
CONFIG_OPTIONS = {"epochs": "--epochs", "batch_size": "--batch-size", "lr": "--lr",
                  "save_every": "--save-every", "checkpoint_every": "--checkpoint-every",
                  "milestones": "--milestones",
                  "supervised_dcd": "--dcd-weight", "amp": "--amp", "init": "--init"}


def _config_error(e: ValueError) -> click.UsageError:
    """A config's ValueError as a usage error naming the option its field came from."""
    option = CONFIG_OPTIONS.get(str(e).split(" ", 1)[0])
    if option is None:
        return click.UsageError(str(e))
    return click.BadParameter(str(e), param_hint=option)


def warn(message: str) -> None:
    """One line on stderr for an option that is accepted but has no effect here."""
    click.echo(f"warning: {message}", err=True)


@click.group()
def main():
    """XMFnet: cross-modal point cloud completion."""


@main.command()
@click.option("--shards", required=True, help=SHARD_HELP)
@click.option("--split", default="train", show_default=True)
@click.option("--val-shards", help="Validation shards (same forms); evaluated every epoch.")
@click.option("--val-split", default="test", show_default=True)
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Run folder: checkpoints/, metrics.jsonl, curves.png.")
@click.option("--mode", default="supervised", show_default=True,
              type=click.Choice(["supervised", "weakly"]))
@click.option("--preset", type=click.Choice(sorted(PRESETS)),
              help="The network: paper (the authors' supervised network), small (the same "
                   "structure scaled down for CPUs: 512 points in and out), small-2048 (small "
                   "with the protocol's 2048 output points) or small-2048in (2048 in and out, "
                   "the bundled weights' network); with --mode weakly these mean their weakly "
                   "supervised networks (-weak). Default: paper.")
@click.option("--unimodal", is_flag=True, help="The ablation without the image branch.")
@click.option("--init-from", type=click.Path(exists=True, dir_okay=False),
              help="Start from these weights: a checkpoint of ours or the authors' (detected); "
                   "fresh optimizer and schedule. Ignored when resuming.")
@click.option("--categories", help="Train on these categories only, e.g. airplane,chair.")
@click.option("--recipe", default="paper", show_default=True, type=click.Choice(["paper", "reference-code"]),
              help="Schedule and weak-mode losses: the paper's, or the authors' code's (which made "
                   "the published numbers); docs/XMFNET.md lists both.")
@click.option("--epochs", type=int, help="Default: the recipe's (paper 200).")
@click.option("--batch-size", type=int,
              help="Per process (GPU) batch. Default: the recipe's (paper 128).")
@click.option("--lr", type=float, help="Default: the recipe's (paper 1e-3).")
@click.option("--milestones",
              help="Epochs at which the learning rate is divided by 10, e.g. 25,125 ('' for none). "
                   "Default: the recipe's.")
@click.option("--dcd-weight", type=float, default=0.0, show_default=True,
              help="Supervised mode: add this weight x the density-aware Chamfer to the L1 "
                   "Chamfer (0: the paper's loss; the CPU demo uses 2).")
@click.option("--init", "init", type=click.Choice(["default", "reference"]),
              help="Weight initialisation: PyTorch's defaults, or the authors' script's "
                   "(convolutions N(0, 0.02), BatchNorm N(1, 0.02)). Default: the recipe's "
                   "(paper: default; reference-code: reference).")
@click.option("--pairing", default="random", show_default=True, type=click.Choice(PAIRINGS),
              help=PAIRING_HELP)
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=0),
              help="Loader processes.")
@click.option("--steps-per-epoch", default=0, type=click.IntRange(min=0),
              help="Batches per epoch for manifest-less shard URLs (an error with a manifest).")
@click.option("--max-steps", default=0, type=click.IntRange(min=0),
              help="Stop (with a checkpoint) after N steps (0: no limit).")
@click.option("--resume/--no-resume", default=True, show_default=True,
              help="Continue from OUT/checkpoints/last.pt when it exists (with the same options).")
@click.option("--allow-changes", is_flag=True,
              help="Resume although options differ from the checkpoint's: the new ones apply "
                   "from its step on, recorded in metrics.jsonl.")
@click.option("--device", default=None, help="cpu, cuda, cuda:1 (default: cuda when present).")
@click.option("--amp", default="auto", show_default=True,
              type=click.Choice(["auto", "none", "bf16", "fp16"]),
              help="Mixed precision: auto = bf16 on GPUs that have it natively (compute "
                   "capability 8.0+: A100, H100), none elsewhere (CPU, V100, T4: try fp16).")
@click.option("--image-weights", type=click.Path(exists=True, dir_okay=False),
              help="A torchvision resnet18 state dict for the image encoder.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--save-every", default=10, show_default=True, type=int)
@click.option("--checkpoint-every", default=0, show_default=True, type=int,
              help="Also write checkpoints/last.pt every N optimizer steps, mid-epoch too (0: at "
                   "epoch ends only); a preempted or restarted run resumes exactly from it.")
@click.option("--no-progress", is_flag=True)
@realism_options
@reading_options
@click.option("--silhouette-source", default="render", show_default=True,
              type=click.Choice(["render", "threshold"]),
              help="Silhouettes of the rendering loss: the stored (rendered) ones, or the image "
                   "binarised as in the paper (wrong once backgrounds or occluders are on).")
@click.option("--sensor", default="none", show_default=True, help=SENSOR_HELP)
@click.option("--sensor-noise", default="fixed", show_default=True,
              type=click.Choice(["fixed", "per-epoch"]),
              help="With --sensor: fixed = the noise `vipc generate --sensor` draws (the same "
                   "partials as a --sensor tree, every epoch), per-epoch = fresh noise each "
                   "time a pair is drawn (an augmentation). Validation always uses fixed.")
def train(shards, split, val_shards, val_split, out, mode, preset, unimodal, init_from,
          categories, recipe, epochs, batch_size, lr, milestones, dcd_weight, init, pairing, workers,
          steps_per_epoch,
          max_steps, resume, allow_changes, device, amp, image_weights, seed, save_every,
          checkpoint_every, no_progress, realism, backgrounds_dir, on_corrupt, cache_dir, cache_size,
          silhouette_source, sensor, sensor_noise):
    """Train XMFnet (supervised, or weakly supervised with the rendering loss).

    Runs as is on one device, or under `torchrun --nproc_per_node=N` with
    DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 alone writes.
    """
    from vipcdata.loaders import make_loader

    from .checkpoints import CheckpointError
    from .config import RECIPES, get_config, weak_preset
    from .distributed import init_distributed, shutdown_distributed
    from .nn import load_resnet18_weights
    from .train import ResumeMismatch, Trainer

    preset = preset or "paper"
    if mode == "weakly":
        preset = weak_preset(preset)
    model_cfg = get_config(preset, unimodal=unimodal)
    chosen = RECIPES[recipe]
    try:
        train_cfg = chosen.train_config(
            "weak" if mode == "weakly" else "supervised", epochs=epochs, batch_size=batch_size, lr=lr,
            milestones=None if milestones is None else _ints(milestones, "--milestones"), amp=amp,
            seed=seed, save_every=save_every, init=init, supervised_dcd=dcd_weight or None,
            checkpoint_every=checkpoint_every)
    except ValueError as e:
        raise _config_error(e) from None
    if image_weights and init_from:
        raise click.UsageError("--image-weights and --init-from both set the image encoder: "
                               "--init-from's checkpoint has one already; give one of them")
    if unimodal and image_weights:
        raise click.BadParameter("a --unimodal network has no image encoder",
                                 param_hint="--image-weights")
    _warn_ignored_realism(realism, backgrounds_dir, cameras_used=mode == "weakly")
    if sensor_noise != "fixed" and sensor == "none":
        warn("--sensor-noise is ignored without --sensor")
    if silhouette_source != "render" and mode != "weakly":
        warn("--silhouette-source is ignored in supervised mode (no rendering loss)")
    batch_size = train_cfg.batch_size
    cats = _categories(categories)
    pairs = _pairs(model_cfg, pairing, sensor, sensor_noise)
    resample = mixup = None
    if train_cfg.mode == "weak":
        from vipcdata.augment import Mixup, RangeImageResample, Resample

        resample = (RangeImageResample(points=model_cfg.num_points) if chosen.resample == "range-image"
                    else Resample())
        mixup = Mixup(**chosen.mixup_config())
    read = _read_config(cache_dir, cache_size)
    try:  # the process's device, known before the loaders: they convert batches there
        device = init_distributed(device).device
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    stream = _stream(shards, split, batch_size=batch_size, mode="exact", seed=seed, pairs=pairs,
                     categories=cats, epoch_batches=steps_per_epoch,
                     transforms=_realism(realism, backgrounds_dir, silhouette_source),
                     on_corrupt=on_corrupt, read=read)
    if stream.config.mode == "exact" and stream.batches_per_epoch == 0:
        pairs_total = sum(s.pairs for s in stream.shards)
        processes = f" x {stream.world_size} processes" if stream.world_size > 1 else ""
        fix = (f"give a --batch-size of at most {pairs_total // stream.world_size}"
               if pairs_total >= stream.world_size else "use fewer processes or more data")
        raise click.BadParameter(
            f"{pairs_total} training pairs make no full batch of {batch_size}{processes}: an "
            f"epoch would train nothing; {fix}", param_hint="--batch-size")
    loader = make_loader(stream, num_workers=workers, device=device)
    val_loader = None
    if val_shards:
        val = _stream(val_shards, val_split, batch_size=batch_size, mode="once", seed=seed,
                      pairs=_pairs(model_cfg, pairing, sensor), categories=cats, shuffle=False,
                      param="--val-shards", on_corrupt=on_corrupt, read=read)
        val_loader = make_loader(val, num_workers=workers, device=device)

    trainer = Trainer(model_cfg, train_cfg, out, resample=resample, mixup=mixup, device=device,
                      progress=not no_progress)
    last = trainer.checkpoint_dir / "last.pt"
    # Rank 0 decides and reads (only it writes checkpoints; other nodes' --out may lack them).
    if resume and trainer.checkpoint_exists(last):
        try:
            changes = trainer.load_checkpoint(last, allow_changes=allow_changes)
        except (ResumeMismatch, CheckpointError) as e:
            raise click.UsageError(f"{e}. Or use another --out, or --no-resume to start over.") from None
        click.echo(f"resumed from {last} at epoch {trainer.epoch}, step {trainer.step}"
                   + (" (--init-from ignored)" if init_from else "")
                   + (" (--image-weights ignored)" if image_weights else "")
                   + (f"; changed: {'; '.join(changes)}" if changes else ""), err=True)
    elif init_from:
        try:
            info = trainer.init_from(init_from)
        except CheckpointError as e:
            raise click.BadParameter(str(e), param_hint="--init-from") from None
        click.echo(f"network {preset}: weights from {init_from} ({info['source']} checkpoint)", err=True)
    elif image_weights:
        try:
            load_resnet18_weights(trainer.model, image_weights)
        except (RuntimeError, ValueError, TypeError, EOFError, pickle.UnpicklingError) as e:
            first = str(e).strip().splitlines()[0]
            raise click.BadParameter(f"{image_weights}: not a resnet18 state dict for this "
                                     f"model's image encoder ({first})",
                                     param_hint="--image-weights") from None

    def epoch_data(epoch: int):
        loader.set_epoch(epoch, trainer.batch_in_epoch if epoch == trainer.data_epoch else 0)
        return loader

    def val_data(epoch: int):
        return val_loader

    with _data_errors(on_corrupt):
        trainer.fit(epoch_data, epochs, max_steps=max_steps or None,
                    val_data=val_data if val_loader is not None else None)
    if trainer.ctx.is_main:
        click.echo(f"done: epoch {trainer.epoch}, step {trainer.step}; {out}/checkpoints, "
                   f"{out}/metrics.jsonl, {out}/curves.png", err=True)
    shutdown_distributed()


@main.command("eval")
@click.option("--checkpoint", required=True, help=CHECKPOINT_HELP)
@click.option("--shards", required=True, help=SHARD_HELP)
@click.option("--split", default="test", show_default=True)
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Where metrics.json, metrics.md and samples.jsonl go (default: "
                   "<run>/eval-<split>/ for a checkpoint in <run>/checkpoints/, else "
                   "<stem>-eval-<split>/ beside the checkpoint file).")
@click.option("--categories", help="Evaluate these categories only.")
@click.option("--pairing", default="random", show_default=True, type=click.Choice(PAIRINGS),
              help=PAIRING_HELP)
@click.option("--gt", "gt", default="protocol", show_default=True, type=click.Choice(GT_CHOICES),
              help="Score against the protocol's GT (a stored GT of more than 2,048 points, as "
                   "the release's 3,500, reduced to 2,048 by FPS from index 0, as the authors' "
                   "evaluation does) or against the GT as stored (every point).")
@click.option("--batch-size", default=32, show_default=True, type=click.IntRange(min=1))
@click.option("--workers", default=2, show_default=True, type=click.IntRange(min=0))
@click.option("--seed", default=0, show_default=True, type=int,
              help="View pairing seed (fixed: the table is deterministic).")
@click.option("--device", default=None)
@realism_options
@reading_options
@click.option("--sensor", default="none", show_default=True,
              help=SENSOR_HELP + " The noise is the generation's: the scores equal those on "
                                 "a `vipc generate --sensor` tree.")
def evaluate(checkpoint, shards, split, out, categories, pairing, gt, batch_size, workers, seed,
             device, realism, backgrounds_dir, on_corrupt, cache_dir, cache_size, sensor):
    """The field's protocol: CD x 10^3 on squared distances and F-score@0.001, per category,
    mean, and per view; a table, JSON and Markdown. --realism evaluates on perturbed images
    (seeded: the same perturbations for every model); --sensor on sensor partials.

    Under `torchrun --nproc_per_node=N` every process scores its share of the pairs (each
    pair once) on its own device; rank 0 gathers them and alone writes and prints the table,
    which equals a single process's."""
    from vipcdata.loaders import make_loader

    from .distributed import gather_lists, init_distributed, shutdown_distributed
    from .evaluate import EvalReport, evaluate_model

    _warn_ignored_realism(realism, backgrounds_dir, cameras_used=False)
    try:
        ctx = init_distributed(device)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    device = ctx.device
    model = _load_model(checkpoint, device)
    stream = _stream(shards, split, batch_size=batch_size, mode="once", seed=seed,
                     pairs=_pairs(model.config, pairing, sensor,
                                  stored_points=model.config.output_points),
                     categories=_categories(categories),
                     shuffle=False, transforms=_realism(realism, backgrounds_dir),
                     on_corrupt=on_corrupt, read=_read_config(cache_dir, cache_size))
    with _data_errors(on_corrupt):
        report = evaluate_model(model, make_loader(stream, num_workers=workers, device=device),
                                device=device, progress=ctx.is_main, gt=gt)
    if ctx.distributed:
        report = EvalReport(gather_lists(report.samples, ctx), report.threshold, gt=report.gt)
    if ctx.is_main:
        out = out or default_eval_dir(checkpoint, split)
        paths = report.save(out)
        click.echo(report.to_markdown())
        click.echo(f"saved: {paths['json']}, {paths['markdown']}", err=True)
    shutdown_distributed()


def default_eval_dir(checkpoint: str, split: str) -> Path:
    """Where `xmfnet eval` writes without --out: the run folder of a checkpoint that sits in
    <run>/checkpoints/ (a training run's layout), else a folder beside the checkpoint named
    after it, so a loose file never sends the results outside its own folder; for a bundled
    model's name, eval-<name>-<split> in the working folder."""
    if not Path(checkpoint).exists():
        return Path(f"eval-{checkpoint}-{split}")
    checkpoint = Path(checkpoint).resolve()
    if checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / f"eval-{split}"
    return checkpoint.parent / f"{checkpoint.stem}-eval-{split}"


@contextlib.contextmanager
def _data_errors(on_corrupt: str):
    """A shard or sample that cannot be used, met while streaming: one line, exit status 1
    (the last checkpoint is the one written before; nothing is saved on the way out)."""
    from vipcdata.storage.codec import SampleError
    from vipcdata.storage.errors import ShardError

    try:
        yield
    except (ShardError, SampleError) as e:
        hint = " (--on-corrupt skip goes on without it)" if on_corrupt == "fail" and \
            isinstance(e, ShardError) else ""
        raise click.ClickException(f"{e}{hint}") from None


def _load_model(checkpoint: str, device):
    """load_model with a bad file reported as one error naming it."""
    from .checkpoints import CheckpointError
    from .inference import load_model

    try:
        return load_model(checkpoint, device)
    except CheckpointError as e:
        raise click.BadParameter(str(e), param_hint="--checkpoint") from None


@main.command("import-checkpoint")
@click.argument("reference", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Our checkpoint file, for xmfnet eval / complete / train --init-from.")
@click.option("--variant", default="auto", show_default=True,
              type=click.Choice(["auto", "supervised", "weakly"]),
              help="Which of the authors' networks the file holds (auto: from its keys).")
def import_checkpoint(reference, out, variant):
    """Convert a checkpoint of the authors' code (github diegovalsesia/XMFnet) into ours.

    REFERENCE is their torch.save dict (with model_state_dict) or a bare state dict, with or
    without a DataParallel 'module.' prefix. Every entry must map to exactly one of ours.
    """
    from .checkpoints import CheckpointError, import_reference, save_model_file
    from .config import PRESETS

    try:
        config, state, info = import_reference(reference, variant)
    except CheckpointError as e:
        raise click.BadParameter(str(e), param_hint="REFERENCE") from None
    save_model_file(out, config, state, epoch=info["epoch"],
                    source={"reference": str(reference), "variant": info["variant"]})
    preset = next(name for name, cfg in PRESETS.items() if cfg == config.replace(unimodal=False))
    epoch = "" if info["epoch"] is None else f", epoch {info['epoch']}"
    click.echo(f"wrote {out}: the authors' {info['variant']} network as preset {preset}{epoch}", err=True)


@main.command("export-checkpoint")
@click.argument("ours", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="A file the authors' code loads: torch.load(f)['model_state_dict'].")
def export_checkpoint(ours, out):
    """Write one of our checkpoints in the authors' format and key names (the paper and
    paper-weak presets run in their code as is)."""
    from .checkpoints import CheckpointError, export_reference, load_any

    try:
        config, state, info = load_any(ours)
        export_reference(out, config, state, info.get("epoch"))
    except CheckpointError as e:
        raise click.BadParameter(str(e), param_hint="OURS") from None
    click.echo(f"wrote {out} ({len(state)} tensors of ours as the authors' state dict)", err=True)


def read_cloud(path: Path):
    """(N, 3) float32 from .npy, .ply (or any trimesh-readable mesh/cloud) or .pcd."""
    import numpy as np

    from vipcdata.generation.meshes import MESH_SUFFIXES, diagnose_mesh_file

    suffix = path.suffix.lower()
    reason = diagnose_mesh_file(path) if suffix in MESH_SUFFIXES else None
    if reason is not None:
        raise click.BadParameter(f"{path}: {reason}", param_hint="--partial")
    try:
        if suffix == ".npy":
            pts = np.load(path, allow_pickle=False)
        elif suffix == ".pcd":
            pts = _read_pcd(path)
        else:
            import trimesh

            geom = trimesh.load(str(path), process=False)
            pts = np.asarray(geom.vertices if hasattr(geom, "vertices") else geom.dump(
                concatenate=True).vertices)
    except Exception as e:
        raise click.BadParameter(f"{path}: unreadable ({type(e).__name__}: {e})",
                                 param_hint="--partial") from None
    pts = np.asarray(pts, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise click.BadParameter(f"{path}: expected N x 3 points, got shape {pts.shape}",
                                 param_hint="--partial")
    if not np.isfinite(pts).all():
        raise click.BadParameter(f"{path}: NaN or infinite coordinates", param_hint="--partial")
    return pts


def _read_pcd(path: Path):
    """x, y, z of an ASCII or uncompressed binary PCD file."""
    import numpy as np

    raw = path.read_bytes()
    header, fields, sizes, types, counts, points = {}, [], [], [], [], 0
    offset = 0
    for line in raw.split(b"\n"):
        offset += len(line) + 1
        words = line.decode("ascii", "replace").split()
        if not words or words[0].startswith("#"):
            continue
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            break
    fields = header["FIELDS"]
    sizes = [int(s) for s in header["SIZE"]]
    types = header["TYPE"]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    points = int(header["POINTS"][0])
    kind = header["DATA"][0].lower()
    if kind == "ascii":
        table = np.loadtxt(raw[offset:].decode().splitlines(), ndmin=2)
        cols = np.cumsum([0] + counts)
        return np.stack([table[:, cols[fields.index(a)]] for a in "xyz"], axis=1)
    if kind != "binary":
        raise ValueError(f"PCD DATA {kind} is not supported (ascii or binary)")
    dtype = np.dtype([(f, f"{ {'F': 'f', 'I': 'i', 'U': 'u'}[t]}{s}", (c,))
                      for f, s, t, c in zip(fields, sizes, types, counts)])
    rec = np.frombuffer(raw, dtype=dtype, count=points, offset=offset)
    return np.stack([rec[a][:, 0] for a in "xyz"], axis=1)


@main.command()
@click.option("--checkpoint", required=True, help=CHECKPOINT_HELP)
@click.option("--partial", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Partial cloud: .ply, .npy (N x 3) or .pcd.")
@click.option("--image", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The view's image (PNG, RGB or RGBA).")
@click.option("--camera", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="cameras.json of a generated object: the partial is in that object's "
                   "canonical frame and is moved into --view's frame (the image's) first.")
@click.option("--view", type=int, help="With --camera: the view of --image (default 0).")
@click.option("--depth", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Instead of --partial: an RGB-D capture's depth (16-bit PNG or .npy), with "
                   "--rgb and --intrinsics.")
@click.option("--rgb", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The capture's colour image, registered to --depth (same camera and size).")
@click.option("--intrinsics", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help='JSON: {"K": 3x3} or {"fx", "fy", "cx", "cy"}.')
@click.option("--mask", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The object's pixels (> 127); default every measured depth pixel.")
@click.option("--depth-scale", type=float,
              help="With --depth: depth units per output unit (default 1000: millimetres in, "
                   "metres out).")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Completed cloud (.ply, .xyz or .obj); a PNG of partial vs completion goes "
                   "beside it.")
@click.option("--device", default=None)
def complete(checkpoint, partial, image, camera, view, depth, rgb, intrinsics, mask,
             depth_scale, out, device):
    """Complete one partial cloud guided by one image, or an RGB-D capture.

    The partial is normalised by its own centroid and largest norm (the GT used in training is
    unknown here), completed, and mapped back to the input's frame and scale. A capture
    (--depth, --rgb, --intrinsics) is back-projected inside --mask and completed in its
    camera's frame (OpenCV axes, depth / --depth-scale units).
    """
    import cv2
    import numpy as np

    from .capture import CaptureError, from_model_frame, read_capture, to_model_frame
    from .inference import complete as run_complete

    if (partial is None) == (depth is None):
        raise click.UsageError("give --partial (with --image) or --depth (with --rgb and "
                               "--intrinsics)")
    if depth is not None and (image or camera):
        raise click.UsageError("--image and --camera go with --partial; a capture has --rgb")
    if depth is None and (rgb or intrinsics or mask):
        raise click.UsageError("--rgb, --intrinsics and --mask go with --depth")
    if depth is not None and intrinsics is None:
        raise click.UsageError("--depth needs --intrinsics")
    if out.suffix.lower() not in CLOUD_SUFFIXES:
        raise click.BadParameter(f"{out}: a completed cloud is written as "
                                 f"{', '.join(CLOUD_SUFFIXES)}", param_hint="--out")
    if view is not None and camera is None:
        warn("--view is ignored without --camera")
    if depth_scale is not None and depth is None:
        warn("--depth-scale is ignored without --depth")
    if depth_scale is not None and not depth_scale > 0:
        raise click.BadParameter(f"must be > 0, got {depth_scale}", param_hint="--depth-scale")
    rotation = np.eye(3) if camera is None else _camera_rotation(camera, view or 0)
    model = _load_model(checkpoint, device or "cpu")
    multimodal = not model.config.unimodal
    if not multimodal and (image or rgb):
        warn(f"{'--image' if image else '--rgb'} is ignored: this checkpoint's network is "
             f"unimodal (no image branch)")
    img = None
    if depth is not None:
        if multimodal and rgb is None:
            raise click.UsageError("this model uses images: pass --rgb")
        try:
            capture = read_capture(depth, rgb, intrinsics, mask,
                                   1000.0 if depth_scale is None else depth_scale)
        except CaptureError as e:
            raise click.UsageError(str(e)) from None
        normalised, center, scale = to_model_frame(capture.points)
        img = capture.image if multimodal else None
        done = run_complete(model, normalised, img).numpy()
        result = from_model_frame(done, center, scale)
    else:
        pts = read_cloud(partial).astype(np.float64)
        pts = pts @ rotation.T
        center = pts.mean(axis=0)
        scale = float(np.linalg.norm(pts - center, axis=1).max()) or 1.0
        normalised = (pts - center) / scale
        if multimodal:
            if image is None:
                raise click.UsageError("this model uses images: pass --image")
            img = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise click.BadParameter(f"{image}: not a readable image", param_hint="--image")
            img = _to_rgb(img)
        done = run_complete(model, normalised.astype(np.float32), img).numpy()
        result = (done.astype(np.float64) * scale + center) @ rotation
    out.parent.mkdir(parents=True, exist_ok=True)
    import trimesh

    trimesh.PointCloud(result).export(out)
    png = out.with_suffix(".png")
    _comparison_png(png, normalised, done)
    click.echo(f"wrote {out} ({len(result)} points) and {png}", err=True)


CLOUD_SUFFIXES = (".ply", ".xyz", ".obj")


def _camera_rotation(camera: Path, view: int):
    """The rotation into ``view``'s frame from a generated object's cameras.json, with a file
    that is not one reported as a usage error naming it."""
    from vipcdata.cameras import reference_rotation

    try:
        views = json.loads(camera.read_text())["views"]
        angles = [(float(v["azimuth"]), float(v["elevation"])) for v in views]
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise click.BadParameter(f"{camera}: not a cameras.json ({type(e).__name__}: {e})",
                                 param_hint="--camera") from None
    except (KeyError, TypeError) as e:
        raise click.BadParameter(f"{camera}: not a cameras.json (no views with azimuth and "
                                 f"elevation: {type(e).__name__} {e})",
                                 param_hint="--camera") from None
    if not 0 <= view < len(angles):
        raise click.BadParameter(f"{camera} has views 0..{len(angles) - 1}, not {view}",
                                 param_hint="--view")
    return reference_rotation(*angles[view])


def _to_rgb(img):
    """cv2 BGR(A)/grey -> RGB uint8 composited on black, as the loaders do."""
    import cv2
    import numpy as np

    from vipcdata.images import composite

    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8:
        img = (img / np.iinfo(img.dtype).max * 255).round().astype(np.uint8)
    order = [2, 1, 0, 3][:img.shape[2]]  # BGR(A) -> RGB(A) planes
    return np.ascontiguousarray(np.moveaxis(composite(np.moveaxis(img[..., order], -1, 0),
                                                      "black"), 0, -1))


def _comparison_png(path: Path, partial, completed, size: int = 320) -> None:
    """Partial (left) and completion (right) seen from the same three-quarter camera."""
    import cv2
    import numpy as np

    from vipcdata.cameras import CameraSampling, make_view
    from vipcdata.drawing import draw_points

    view = make_view(45.0, 25.0, 0.8, CameraSampling(), size, size)
    panels = []
    for name, pts in (("partial", partial), ("completion", completed)):
        cam = np.asarray(pts, np.float64) @ view.R.T + view.t
        img = draw_points(cam, view.K, size, size, radius=2)
        cv2.putText(img, f"{name} ({len(pts)})", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (20, 20, 20), 1, cv2.LINE_AA)
        panels.append(img)
    cv2.imwrite(str(path), np.concatenate(panels, axis=1)[..., ::-1])


if __name__ == "__main__":
    main()
