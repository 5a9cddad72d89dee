"""What the `xmfnet` commands share: option groups made from config fields, and the
translation of the library's refusals into one-line command-line errors."""

from __future__ import annotations

import contextlib

import click

from . import pretrained
from .options import Categories, field_option, field_values, option_names
from .refine import RefineSpec
from .run import DataSpec, SpecError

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


def refine_spec(ctx: click.Context) -> RefineSpec:
    """The refinement the options ask for; a combination it refuses as a usage error."""
    try:
        return RefineSpec(**field_values(ctx, RefineSpec))
    except ValueError as e:
        raise click.BadParameter(str(e), param_hint="--refine-k") from None


def warn(message: str) -> None:
    """One line on stderr for an option that is accepted but has no effect here."""
    click.echo(f"warning: {message}", err=True)


@contextlib.contextmanager
def spec_errors(command: click.Command):
    """A refused run (``SpecError``) as a usage error naming the options its fields came from."""
    try:
        yield
    except SpecError as e:
        if e.field == "resume":
            raise click.UsageError(f"{e}. Or use another --out, or --no-resume to start over.") from None
        options = option_names(command)
        message, option = e.worded(lambda name: options.get(name, name)), options.get(e.field)
        raise (click.BadParameter(message, param_hint=option) if option else click.UsageError(message)) from None


@contextlib.contextmanager
def data_errors(on_corrupt: str):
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


def load_checkpoint(checkpoint: str, device):
    """load_model with a bad file reported as one error naming it."""
    from .checkpoints import CheckpointError
    from .inference import load_model

    try:
        return load_model(checkpoint, device)
    except CheckpointError as e:
        raise click.BadParameter(str(e), param_hint="--checkpoint") from None
