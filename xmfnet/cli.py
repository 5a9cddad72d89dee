"""`xmfnet`: train, evaluate and use the model. Parses options and prints; the work is done by
xmfnet.run, xmfnet.evaluate, xmfnet.inference, xmfnet.capture and xmfnet.clouds. Options of config
fields are made from them (xmfnet.options, grouped in xmfnet.cli_support): defaults and help
live in the dataclasses."""

from __future__ import annotations

import inspect
from pathlib import Path

import click
import torch

from .capture import read_capture
from .config import PRESETS, RECIPES, TrainConfig
from .evaluate import EvalSpec, default_eval_dir
from .modes import training_mode
from .options import IntList, ModeChoice, field_option, field_values
from .cli_support import (CHECKPOINT_HELP, data_errors, data_options, load_checkpoint, refine_options,
                          refine_spec, spec_errors, warn)
from .run import DataSpec, LoopSpec, ModelSpec, RecipeSpec, RunSpec, ignored_options

DEPTH_SCALE = inspect.signature(read_capture).parameters["depth_scale"].default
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
@field_option(TrainConfig, "supervised_fscore", "--fscore-weight")
@field_option(TrainConfig, "fscore_softness")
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
@field_option(LoopSpec, "val_every", type=click.IntRange(min=1))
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
    for message in ignored_options(spec.data, training_mode(spec.recipe.mode).uses_cameras):
        warn(message)
    with spec_errors(ctx.command):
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
    with data_errors(spec.data.on_corrupt):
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
@field_option(LoopSpec, "progress", "--progress/--no-progress", show_default=True)
@click.pass_context
def evaluate(ctx, checkpoint, out, device, progress, **_):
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
    refine = refine_spec(ctx)
    data = DataSpec(**field_values(ctx, DataSpec), split=how.split)
    for message in ignored_options(data, cameras_used=False):
        warn(message)
    try:
        ctx_dist = init_distributed(device)
    except ValueError as e:
        raise click.UsageError(str(e)) from None
    device = ctx_dist.device
    model = load_checkpoint(checkpoint, device)
    with spec_errors(ctx.command):
        loader = eval_loader(data, model.config, batch_size=how.batch_size, seed=how.seed, device=device,
                             stored_points=model.config.output_points)
    with data_errors(data.on_corrupt):
        report = evaluate_model(model, loader, device=device,
                                progress=ctx_dist.is_main and progress, gt=how.gt, refine=refine)
    if ctx_dist.distributed:
        report = EvalReport(gather_lists(report.samples, ctx_dist), report.threshold, gt=report.gt,
                            refine=report.refine)
    if ctx_dist.is_main:
        out = out or default_eval_dir(checkpoint, how.split)
        paths = report.save(out)
        click.echo(report.to_markdown())
        click.echo(f"saved: {paths['json']}, {paths['markdown']}", err=True)
    shutdown_distributed()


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
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The ground truth, in the partial's frame (e.g. the tree's GT .dat of the same "
                   "view), drawn beside the completion in the PNG.")
@refine_options
@click.option("--device", default=None)
@click.pass_context
def complete(ctx, checkpoint, partial, image, camera, view, depth, rgb, intrinsics, mask,
             depth_scale, out, gt_path, device, **_):
    """Complete one partial cloud guided by one image, or an RGB-D capture, and draw it: three
    views of the partial, the completion (the points the network added in orange) and --gt.

    The partial is normalised by its own centroid and largest norm (the GT used in training is
    unknown here), completed, and mapped back to the input's frame and scale. A capture
    (--depth, --rgb, --intrinsics) is back-projected inside --mask and completed in its
    camera's frame (OpenCV axes, depth / --depth-scale units). --refine SNAP moves the
    completion's points within SNAP of the partial (in the normalised frame) onto it:
    post-processing, off by default.
    """
    from vipcdata.drawing import comparison_picture, write_sheet

    from .capture import CaptureError, from_model_frame, into_model_frame, read_input, to_model_frame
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
    refine = refine_spec(ctx)
    if out.suffix.lower() not in CLOUD_SUFFIXES:
        raise click.BadParameter(f"{out}: a completed cloud is written as "
                                 f"{', '.join(CLOUD_SUFFIXES)}", param_hint="--out")
    if view is not None and camera is None:
        warn("--view is ignored without --camera")
    if depth_scale is not None and depth is None:
        warn("--depth-scale is ignored without --depth")
    model = load_checkpoint(checkpoint, device or "cpu")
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
    try:
        truth = None if gt_path is None else read_cloud(gt_path)
    except CloudError as e:
        raise click.BadParameter(str(e), param_hint="--gt") from None
    normalised, center, scale = to_model_frame(points, rotation)
    done = run_complete(model, normalised, img)
    done = refine.apply(torch.as_tensor(normalised, dtype=torch.float32)[None], done[None])[0].numpy()
    result = from_model_frame(done, center, scale, rotation)
    write_cloud(out, result)
    png = out.with_suffix(".png")
    write_sheet(png, comparison_picture(
        normalised, done, None if truth is None else into_model_frame(truth, center, scale, rotation)))
    click.echo(f"wrote {out} ({len(result)} points) and {png}", err=True)


if __name__ == "__main__":
    main()
