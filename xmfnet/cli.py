"""`xmfnet`: train, evaluate and use the model. Parses options and prints; the work is done by
xmfnet.run (training runs), xmfnet.evaluate, xmfnet.inference and xmfnet.clouds."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import click

from vipcdata.sensors import SENSOR_CHOICES
from vipcdata.storage.fetch import FOREIGN_HELP

from . import pretrained
from .config import AMP_MODES, INIT_MODES, MODES, PRESETS, RECIPES, canonical_mode
from .evaluate import GT_CHOICES
from .run import ON_CORRUPT, PAIRINGS, SENSOR_NOISE, SILHOUETTE_SOURCES, SpecError

SHARD_HELP = ("A split manifest (<split>.json) or a folder holding one (the split is chosen by "
              "--split), as a local path or a URL: file://, http(s)://, s3://, gs://, ... "
              "(fsspec backends: the s3, gcs, azure extras); or shard URLs (a brace pattern; "
              "streamed in resampled mode, training only).")


def reading_options(fn):
    """``--on-corrupt``, ``--cache-dir``, ``--cache-size``, ``--allow-foreign-shards``
    (vipcdata.storage.fetch)."""
    fn = click.option("--allow-foreign-shards", is_flag=True, help=FOREIGN_HELP)(fn)
    fn = click.option("--cache-size", default=50.0, show_default=True, type=float,
                      help="With --cache-dir: the most it holds, in GB (least recently used "
                           "shards are removed first).")(fn)
    fn = click.option("--cache-dir", type=click.Path(file_okay=False),
                      help="Keep remote shards here once verified: later epochs and runs read "
                           "them locally.")(fn)
    return click.option("--on-corrupt", default="fail", show_default=True,
                        type=click.Choice(ON_CORRUPT),
                        help="A shard whose bytes differ from the manifest (size, sha256), "
                             "truncated or missing: stop with one line naming it, or skip it "
                             "(a warning, and a skipped_shard record with the pairs lost in "
                             "metrics.jsonl; every rank keeps the manifest's batch count).")(fn)


PAIRING_HELP = ("View pairing: random or aligned image views; 'reference' also copies the "
                "reference preprocessing (the partial repeated to 3,500 points, FPS from index 0 "
                "to the network's input), 'reference-aligned' that with aligned views (the "
                "authors' view_align=True).")


CHECKPOINT_HELP = ("A checkpoint file (ours or the authors'), or the name of a bundled pretrained "
                   f"model: {', '.join(pretrained.names())} (xmfnet/pretrained).")

SENSOR_HELP = ("Partials as a depth sensor measures them, from the shards' depth maps (`vipc "
               "shard --depth` of a clean `vipc generate` tree): none (the stored partials), "
               f"{', '.join(SENSOR_CHOICES[1:])}, or a JSON file of vipcdata.sensors.SensorModel "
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


def _warn_ignored_realism(spec: str, folder, cameras_used: bool) -> None:
    """Warn about realism options that would change nothing: --backgrounds-dir without
    backgrounds, and calibration (it perturbs the rendering loss's cameras) where no camera is
    used. An unknown name is left to the run's error."""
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


# The option each RunSpec (and TrainConfig) field comes from: a refusal naming the field is
# reported against the option.
OPTIONS = {"shards": "--shards", "val_shards": "--val-shards", "steps_per_epoch": "--steps-per-epoch",
           "cache_gb": "--cache-size", "sensor": "--sensor", "realism": "--realism",
           "init_from": "--init-from", "image_weights": "--image-weights",
           "epochs": "--epochs", "batch_size": "--batch-size", "lr": "--lr",
           "save_every": "--save-every", "checkpoint_every": "--checkpoint-every",
           "milestones": "--milestones", "supervised_dcd": "--dcd-weight", "amp": "--amp",
           "init": "--init"}


def _usage_error(e: SpecError) -> click.UsageError:
    """A refused run as a usage error naming the option its field came from."""
    if e.field == "resume":
        return click.UsageError(f"{e}. Or use another --out, or --no-resume to start over.")
    option = OPTIONS.get(e.field)
    return click.BadParameter(str(e), param_hint=option) if option else click.UsageError(str(e))


class ModeChoice(click.Choice):
    """``--mode`` (one of ``xmfnet.config.MODES``) and ``--variant`` (``extra`` first); the former
    spelling "weakly" (recorded commands, runs started before the rename) is read as "weak"."""

    def __init__(self, extra: tuple[str, ...] = ()):
        super().__init__([*extra, *MODES])

    def convert(self, value, param, ctx):
        return super().convert(canonical_mode(value), param, ctx)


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
@click.option("--mode", default="supervised", show_default=True, type=ModeChoice())
@click.option("--preset", type=click.Choice(sorted(PRESETS)),
              help="The network: paper (the authors' supervised network), small (the same "
                   "structure scaled down for CPUs: 512 points in and out), small-2048 (small "
                   "with the protocol's 2048 output points) or small-2048in (2048 in and out, "
                   "the bundled weights' network); with --mode weak these mean their weakly "
                   "supervised networks (-weak). Default: paper.")
@click.option("--unimodal", is_flag=True, help="The ablation without the image branch.")
@click.option("--init-from", type=click.Path(exists=True, dir_okay=False),
              help="Start from these weights: a checkpoint of ours or the authors' (detected); "
                   "fresh optimizer and schedule. Ignored when resuming.")
@click.option("--categories", help="Train on these categories only, e.g. airplane,chair.")
@click.option("--recipe", default="paper", show_default=True, type=click.Choice(list(RECIPES)),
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
@click.option("--init", "init", type=click.Choice(INIT_MODES),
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
              type=click.Choice(AMP_MODES),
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
              type=click.Choice(SILHOUETTE_SOURCES),
              help="Silhouettes of the rendering loss: the stored (rendered) ones, or the image "
                   "binarised as in the paper (wrong once backgrounds or occluders are on).")
@click.option("--sensor", default="none", show_default=True, help=SENSOR_HELP)
@click.option("--sensor-noise", default="fixed", show_default=True,
              type=click.Choice(SENSOR_NOISE),
              help="With --sensor: fixed = the noise `vipc generate --sensor` draws (the same "
                   "partials as a --sensor tree, every epoch), per-epoch = fresh noise each "
                   "time a pair is drawn (an augmentation). Validation always uses fixed.")
def train(shards, split, val_shards, val_split, out, mode, preset, unimodal, init_from,
          categories, recipe, epochs, batch_size, lr, milestones, dcd_weight, init, pairing, workers,
          steps_per_epoch,
          max_steps, resume, allow_changes, device, amp, image_weights, seed, save_every,
          checkpoint_every, no_progress, realism, backgrounds_dir, on_corrupt, cache_dir, cache_size,
          allow_foreign_shards, silhouette_source, sensor, sensor_noise):
    """Train XMFnet (supervised, or weakly supervised with the rendering loss).

    Runs as is on one device, or under `torchrun --nproc_per_node=N` with
    DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 alone writes.
    """
    from .distributed import shutdown_distributed
    from .run import DataSpec, LoopSpec, ModelSpec, RecipeSpec, RunSpec, build

    spec = RunSpec(
        data=DataSpec(shards=shards, split=split, val_shards=val_shards, val_split=val_split,
                      categories=_categories(categories), pairing=pairing, realism=realism,
                      backgrounds_dir=backgrounds_dir, silhouette_source=silhouette_source,
                      sensor=sensor, sensor_noise=sensor_noise, steps_per_epoch=steps_per_epoch,
                      workers=workers, on_corrupt=on_corrupt, cache_dir=cache_dir, cache_gb=cache_size,
                      allow_foreign_shards=allow_foreign_shards),
        model=ModelSpec(preset=preset or "paper", unimodal=unimodal, init=init, init_from=init_from,
                        image_weights=image_weights),
        recipe=RecipeSpec(mode=mode, name=recipe, dcd_weight=dcd_weight),
        loop=LoopSpec(out=out, epochs=epochs, batch_size=batch_size, lr=lr,
                      milestones=None if milestones is None else _ints(milestones, "--milestones"),
                      max_steps=max_steps, save_every=save_every, checkpoint_every=checkpoint_every,
                      device=device, amp=amp, seed=seed, resume=resume, allow_changes=allow_changes,
                      progress=not no_progress))
    if image_weights and init_from:
        raise click.UsageError("--image-weights and --init-from both set the image encoder: "
                               "--init-from's checkpoint has one already; give one of them")
    _warn_ignored_realism(realism, backgrounds_dir, cameras_used=mode == "weak")
    if sensor_noise != "fixed" and sensor == "none":
        warn("--sensor-noise is ignored without --sensor")
    if silhouette_source != "render" and mode != "weak":
        warn("--silhouette-source is ignored in supervised mode (no rendering loss)")
    try:
        run = build(spec)
    except SpecError as e:
        raise _usage_error(e) from None
    trainer = run.trainer
    if run.resumed_from is not None:
        click.echo(f"resumed from {run.resumed_from} at epoch {trainer.epoch}, step {trainer.step}"
                   + (" (--init-from ignored)" if init_from else "")
                   + (" (--image-weights ignored)" if image_weights else "")
                   + (f"; changed: {'; '.join(run.changes)}" if run.changes else ""), err=True)
    elif run.init_info is not None:
        click.echo(f"network {spec.preset}: weights from {init_from} ({run.init_info['source']} "
                   "checkpoint)", err=True)
    with _data_errors(on_corrupt):
        run.fit()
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
@click.option("--no-progress", is_flag=True)
@realism_options
@reading_options
@click.option("--sensor", default="none", show_default=True,
              help=SENSOR_HELP + " The noise is the generation's: the scores equal those on "
                                 "a `vipc generate --sensor` tree.")
def evaluate(checkpoint, shards, split, out, categories, pairing, gt, batch_size, workers, seed,
             device, no_progress, realism, backgrounds_dir, on_corrupt, cache_dir, cache_size,
             allow_foreign_shards,
             sensor):
    """The field's protocol: CD x 10^3 on squared distances and F-score@0.001, per category,
    mean, and per view; a table, JSON and Markdown. --realism evaluates on perturbed images
    (seeded: the same perturbations for every model); --sensor on sensor partials.

    Under `torchrun --nproc_per_node=N` every process scores its share of the pairs (each
    pair once) on its own device; rank 0 gathers them and alone writes and prints the table,
    which equals a single process's."""
    from .distributed import gather_lists, init_distributed, shutdown_distributed
    from .evaluate import EvalReport, evaluate_model
    from .run import DataSpec, eval_loader

    _warn_ignored_realism(realism, backgrounds_dir, cameras_used=False)
    try:
        ctx = init_distributed(device)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    device = ctx.device
    model = _load_model(checkpoint, device)
    data = DataSpec(shards=shards, split=split, categories=_categories(categories), pairing=pairing,
                    realism=realism, backgrounds_dir=backgrounds_dir, sensor=sensor, workers=workers,
                    on_corrupt=on_corrupt, cache_dir=cache_dir, cache_gb=cache_size,
                    allow_foreign_shards=allow_foreign_shards)
    try:
        loader = eval_loader(data, model.config, batch_size=batch_size, seed=seed, device=device,
                             stored_points=model.config.output_points)
    except SpecError as e:
        raise _usage_error(e) from None
    with _data_errors(on_corrupt):
        report = evaluate_model(model, loader, device=device,
                                progress=ctx.is_main and not no_progress, gt=gt)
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
              type=ModeChoice(extra=("auto",)),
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

    from vipcdata.drawing import comparison_picture, to_rgb, write_sheet

    from .capture import CaptureError, from_model_frame, read_capture, to_model_frame
    from .clouds import CLOUD_SUFFIXES, CloudError, read_cloud, write_cloud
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
        try:
            pts = read_cloud(partial).astype(np.float64)
        except CloudError as e:
            raise click.BadParameter(str(e), param_hint="--partial") from None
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
            img = to_rgb(img)
        done = run_complete(model, normalised.astype(np.float32), img).numpy()
        result = (done.astype(np.float64) * scale + center) @ rotation
    write_cloud(out, result)
    png = out.with_suffix(".png")
    write_sheet(png, comparison_picture(normalised, done))
    click.echo(f"wrote {out} ({len(result)} points) and {png}", err=True)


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


if __name__ == "__main__":
    main()
