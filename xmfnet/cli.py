"""`xmfnet`: train, evaluate and use the model. Parses options and prints; the work is done by
xmfnet.run, xmfnet.evaluate, xmfnet.inference, xmfnet.capture and xmfnet.clouds. Options of config
fields are made from them (xmfnet.options): defaults and help live in the dataclasses."""

from __future__ import annotations

import contextlib
import inspect
from pathlib import Path

import click
import torch

from . import pretrained
from .capture import read_capture
from .config import PRESETS, RECIPES, TrainConfig, default_of
from .evaluate import EvalSpec, default_eval_dir
from .modes import training_mode
from .options import Categories, IntList, ModeChoice, field_option, field_values, option_names
from .refine import RefineSpec
from .run import DataSpec, LoopSpec, ModelSpec, RecipeSpec, RunSpec, SpecError

DEPTH_SCALE = inspect.signature(read_capture).parameters["depth_scale"].default
CHECKPOINT_HELP = ("A checkpoint file (ours or the authors'), or the name of a bundled pretrained "
                   f"model: {', '.join(pretrained.names())} (xmfnet/pretrained).")


def data_options(fn):
    """The ``DataSpec`` options of train and eval: categories, pairing, realism, sensor, reading
    (cache, corrupt and foreign shards)."""
    for option in reversed((
            field_option(DataSpec, "categories", type=Categories(), show_default=False),
            field_option(DataSpec, "pairing"),
            field_option(DataSpec, "workers", type=click.IntRange(min=0)),
            field_option(DataSpec, "realism"),
            field_option(DataSpec, "backgrounds_dir", type=click.Path(exists=True, file_okay=False)),
            field_option(DataSpec, "sensor"),
            field_option(DataSpec, "on_corrupt"),
            field_option(DataSpec, "cache_dir", type=click.Path(file_okay=False)),
            field_option(DataSpec, "cache_gb", "--cache-size"),
            field_option(DataSpec, "allow_foreign_shards", is_flag=True))):
        fn = option(fn)
    return fn


def refine_options(fn):
    """The ``RefineSpec`` options of eval and complete: --refine SNAP (0: off), its method and k."""
    for option in reversed((
            field_option(RefineSpec, "snap", "--refine", type=click.FloatRange(min=0)),
            field_option(RefineSpec, "method", "--refine-method"),
            field_option(RefineSpec, "neighbours", "--refine-k", type=click.IntRange(min=1)))):
        fn = option(fn)
    return fn


def _refine_spec(ctx: click.Context) -> RefineSpec:
    """The refinement the options ask for; a combination it refuses as a usage error."""
    try:
        return RefineSpec(**field_values(ctx, RefineSpec))
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--refine-k") from None


def warn(message: str) -> None:
    """One line on stderr for an option that is accepted but has no effect here."""
    click.echo(f"warning: {message}", err=True)


def _warn_ignored(data: DataSpec, cameras_used: bool) -> None:
    """Warn of data options that change nothing: --backgrounds-dir without backgrounds, calibration
    and the silhouettes where no camera is used (no rendering loss). Unknown names: the run's error."""
    names = {n.strip() for n in data.realism.split(",")}
    if data.backgrounds_dir and not names & {"backgrounds", "all"}:
        warn("--backgrounds-dir is ignored without backgrounds in --realism")
    if "calibration" in names and not cameras_used:
        warn("--realism calibration is ignored here: it perturbs the cameras of the weakly "
             "supervised rendering loss, which this run does not use")
    if data.sensor_noise != default_of(DataSpec, "sensor_noise") and data.sensor == "none":
        warn("--sensor-noise is ignored without --sensor")
    if data.silhouette_source != default_of(DataSpec, "silhouette_source") and not cameras_used:
        warn("--silhouette-source is ignored in supervised mode (no rendering loss)")


@contextlib.contextmanager
def _spec_errors(command: click.Command):
    """A refused run (``SpecError``) as a usage error naming the options its fields came from."""
    try:
        yield
    except SpecError as e:
        if e.field == "resume":
            raise click.UsageError(f"{e}. Or use another --out, or --no-resume to start over.") from None
        options = option_names(command)
        message, option = e.worded(lambda name: options.get(name, name)), options.get(e.field)
        raise (click.BadParameter(message, param_hint=option) if option else click.UsageError(message)) from None


@click.group()
def main():
    """XMFnet: cross-modal point cloud completion."""


@main.command()
@field_option(DataSpec, "shards", required=True)
@field_option(DataSpec, "split")
@field_option(DataSpec, "val_shards")
@field_option(DataSpec, "val_split")
@field_option(LoopSpec, "out", required=True, type=click.Path(file_okay=False, path_type=Path))
@field_option(RecipeSpec, "mode", type=ModeChoice())
@field_option(ModelSpec, "preset", type=click.Choice(sorted(PRESETS)))
@field_option(ModelSpec, "unimodal", is_flag=True)
@field_option(ModelSpec, "init_from", type=click.Path(exists=True, dir_okay=False))
@field_option(ModelSpec, "image_weights", type=click.Path(exists=True, dir_okay=False))
@field_option(RecipeSpec, "name", "--recipe", type=click.Choice(list(RECIPES)))
@field_option(TrainConfig, "epochs")
@field_option(TrainConfig, "batch_size")
@field_option(TrainConfig, "lr")
@field_option(TrainConfig, "milestones", type=IntList(), extra_help="E.g. 25,125 ('' for none).")
@field_option(TrainConfig, "supervised_dcd", "--dcd-weight")
@field_option(TrainConfig, "init")
@field_option(TrainConfig, "amp")
@field_option(TrainConfig, "seed")
@field_option(TrainConfig, "save_every")
@field_option(TrainConfig, "checkpoint_every")
@data_options
@field_option(DataSpec, "steps_per_epoch", type=click.IntRange(min=0))
@field_option(DataSpec, "silhouette_source")
@field_option(DataSpec, "sensor_noise")
@field_option(LoopSpec, "max_steps", type=click.IntRange(min=0))
@field_option(LoopSpec, "resume", "--resume/--no-resume", show_default=True)
@field_option(LoopSpec, "allow_changes", is_flag=True)
@field_option(LoopSpec, "device")
@field_option(LoopSpec, "progress", "--progress/--no-progress", show_default=True)
@click.pass_context
def train(ctx, **_):
    """Train XMFnet (supervised, or weakly supervised with the rendering loss).

    Runs as is on one device, or under `torchrun --nproc_per_node=N` with
    DistributedDataParallel (NCCL on CUDA, gloo on CPU); rank 0 alone writes.
    """
    from .distributed import shutdown_distributed
    from .run import build

    spec = RunSpec(data=DataSpec(**field_values(ctx, DataSpec)), model=ModelSpec(**field_values(ctx, ModelSpec)),
                   recipe=RecipeSpec(**field_values(ctx, RecipeSpec), options=field_values(ctx, TrainConfig)),
                   loop=LoopSpec(**field_values(ctx, LoopSpec)))
    _warn_ignored(spec.data, cameras_used=training_mode(spec.recipe.mode).uses_cameras)
    with _spec_errors(ctx.command):
        run = build(spec)
    trainer, m = run.trainer, spec.model
    if run.resumed_from is not None:
        click.echo(f"resumed from {run.resumed_from} at epoch {trainer.epoch}, step {trainer.step}"
                   + (" (--init-from ignored)" if m.init_from else "")
                   + (" (--image-weights ignored)" if m.image_weights else "")
                   + (f"; changed: {'; '.join(run.changes)}" if run.changes else ""), err=True)
    elif run.init_info is not None:
        click.echo(f"network {spec.preset}: weights from {m.init_from} ({run.init_info['source']} "
                   "checkpoint)", err=True)
    with _data_errors(spec.data.on_corrupt):
        run.fit()
    if trainer.ctx.is_main:
        out = spec.loop.out
        click.echo(f"done: epoch {trainer.epoch}, step {trainer.step}; {out}/checkpoints, "
                   f"{out}/metrics.jsonl, {out}/curves.png", err=True)
    shutdown_distributed()


@main.command("eval")
@click.option("--checkpoint", required=True, help=CHECKPOINT_HELP)
@field_option(DataSpec, "shards", required=True)
@field_option(EvalSpec, "split")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Where metrics.json, metrics.md and samples.jsonl go (default: "
                   "<run>/eval-<split>/ for a checkpoint in <run>/checkpoints/, else "
                   "<stem>-eval-<split>/ beside the checkpoint file).")
@field_option(EvalSpec, "gt")
@field_option(EvalSpec, "batch_size", type=click.IntRange(min=1))
@field_option(EvalSpec, "seed")
@data_options
@refine_options
@field_option(LoopSpec, "device")
@click.option("--no-progress", is_flag=True)
@click.pass_context
def evaluate(ctx, checkpoint, out, device, no_progress, **_):
    """The field's protocol: CD x 10^3 on squared distances and F-score@0.001, per category,
    mean, and per view; a table, JSON and Markdown. --realism evaluates on perturbed images
    (seeded: the same perturbations for every model); --sensor on sensor partials (the
    generation's noise: the scores equal those on a `vipc generate --sensor` tree).

    Under `torchrun --nproc_per_node=N` every process scores its share of the pairs (each
    pair once) on its own device; rank 0 gathers them and alone writes and prints the table,
    which equals a single process's. --refine SNAP scores the completions after moving their
    points near the partial onto it (post-processing, not the network; off by default)."""
    from .distributed import gather_lists, init_distributed, shutdown_distributed
    from .evaluate import EvalReport, evaluate_model
    from .run import eval_loader

    how = EvalSpec(**field_values(ctx, EvalSpec))
    refine = _refine_spec(ctx)
    data = DataSpec(**field_values(ctx, DataSpec), split=how.split)
    _warn_ignored(data, cameras_used=False)
    try:
        ctx_dist = init_distributed(device)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    device = ctx_dist.device
    model = _load_model(checkpoint, device)
    with _spec_errors(ctx.command):
        loader = eval_loader(data, model.config, batch_size=how.batch_size, seed=how.seed, device=device,
                             stored_points=model.config.output_points)
    with _data_errors(data.on_corrupt):
        report = evaluate_model(model, loader, device=device,
                                progress=ctx_dist.is_main and not no_progress, gt=how.gt, refine=refine)
    if ctx_dist.distributed:
        report = EvalReport(gather_lists(report.samples, ctx_dist), report.threshold, gt=report.gt,
                            refine=report.refine)
    if ctx_dist.is_main:
        out = out or default_eval_dir(checkpoint, how.split)
        paths = report.save(out)
        click.echo(report.to_markdown())
        click.echo(f"saved: {paths['json']}, {paths['markdown']}", err=True)
    shutdown_distributed()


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
    from .config import preset_name

    try:
        config, state, info = import_reference(reference, variant)
    except CheckpointError as e:
        raise click.BadParameter(str(e), param_hint="REFERENCE") from None
    save_model_file(out, config, state, epoch=info["epoch"],
                    source={"reference": str(reference), "variant": info["variant"]})
    at = "" if info["epoch"] is None else f", epoch {info['epoch']}"
    click.echo(f"wrote {out}: the authors' {info['variant']} network as preset {preset_name(config)}{at}", err=True)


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
              help=f"With --depth: depth units per output unit (default {DEPTH_SCALE:g}: millimetres "
                   "in, metres out).")
@click.option("--out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Completed cloud (.ply, .xyz or .obj); a PNG of partial vs completion goes "
                   "beside it.")
@refine_options
@click.option("--device", default=None)
@click.pass_context
def complete(ctx, checkpoint, partial, image, camera, view, depth, rgb, intrinsics, mask,
             depth_scale, out, device, **_):
    """Complete one partial cloud guided by one image, or an RGB-D capture.

    The partial is normalised by its own centroid and largest norm (the GT used in training is
    unknown here), completed, and mapped back to the input's frame and scale. A capture
    (--depth, --rgb, --intrinsics) is back-projected inside --mask and completed in its
    camera's frame (OpenCV axes, depth / --depth-scale units). --refine SNAP moves the
    completion's points within SNAP of the partial (in the normalised frame) onto it:
    post-processing, off by default.
    """
    from vipcdata.drawing import comparison_picture, write_sheet

    from .capture import CaptureError, from_model_frame, read_input, to_model_frame
    from .clouds import CLOUD_SUFFIXES, CloudError, write_cloud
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
    refine = _refine_spec(ctx)
    if out.suffix.lower() not in CLOUD_SUFFIXES:
        raise click.BadParameter(f"{out}: a completed cloud is written as "
                                 f"{', '.join(CLOUD_SUFFIXES)}", param_hint="--out")
    if view is not None and camera is None:
        warn("--view is ignored without --camera")
    if depth_scale is not None and depth is None:
        warn("--depth-scale is ignored without --depth")
    model = _load_model(checkpoint, device or "cpu")
    multimodal = not model.config.unimodal
    if not multimodal and (image or rgb):
        warn(f"{'--image' if image else '--rgb'} is ignored: this checkpoint's network is "
             f"unimodal (no image branch)")
    try:
        points, img, rotation = read_input(partial, image if multimodal else None, camera, view or 0,
                                           depth, rgb if multimodal else None, intrinsics, mask, depth_scale)
    except CloudError as e:
        raise click.BadParameter(str(e), param_hint="--partial") from None
    except CaptureError as e:
        if e.argument is None and depth is not None:
            raise click.UsageError(str(e)) from None
        raise click.BadParameter(str(e), param_hint=f"--{e.argument or 'camera'}") from None
    if multimodal and img is None:
        raise click.UsageError(f"this model uses images: pass {'--rgb' if depth else '--image'}")
    normalised, center, scale = to_model_frame(points, rotation)
    done = run_complete(model, normalised, img)
    done = refine.apply(torch.as_tensor(normalised, dtype=torch.float32)[None], done[None])[0].numpy()
    result = from_model_frame(done, center, scale, rotation)
    write_cloud(out, result)
    png = out.with_suffix(".png")
    write_sheet(png, comparison_picture(normalised, done))
    click.echo(f"wrote {out} ({len(result)} points) and {png}", err=True)


if __name__ == "__main__":
    main()
