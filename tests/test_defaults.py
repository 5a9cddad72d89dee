"""Each default has one home: every option of `xmfnet` and `vipc` that sets a config dataclass field
gives that field's default, so no default is declared twice with two values."""

import dataclasses
import inspect

import click
import pytest

from vipcdata.cameras import CameraSampling
from vipcdata.cli import main as vipc
from vipcdata.generation.corpus import build_corpus
from vipcdata.generation.generate import GenerateConfig
from vipcdata.sensors import sensor_model
from vipcdata.storage.shards import ShardConfig, parse_size
from vipcdata.storage.tree import SplitSpec
from xmfnet.cli import main as xmf
from xmfnet.config import TrainConfig, default_of, help_of
from xmfnet.evaluate import EvalSpec
from xmfnet.options import FieldOption, field_option
from xmfnet.refine import RefineSpec
from xmfnet.run import DataSpec, LoopSpec, ModelSpec, RecipeSpec

XMF_CONFIGS = (DataSpec, ModelSpec, RecipeSpec, LoopSpec, TrainConfig, EvalSpec, RefineSpec)


def _ranges(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(","))


# vipc: each command's config dataclasses, and options named otherwise than their field:
# option name -> (field name, the option's default as the field holds it).
VIPC = {
    "generate": ((GenerateConfig, CameraSampling), {
        "azimuth": ("azimuth_deg", _ranges), "elevation": ("elevation_deg", _ranges),
        "distance_ratio": ("distance_ratio", _ranges), "fov": ("fov_deg", float),
        "sensor": ("sensor", sensor_model)}),
    "shard": ((ShardConfig, SplitSpec), {"maxsize": ("maxsize", parse_size)}),
    # the corpus's split lists name as many views as `vipc generate` renders
    "corpus": ((GenerateConfig,), {}),
}


def _options(group: click.Group):
    for name, command in sorted(group.commands.items()):
        for param in command.params:
            if isinstance(param, click.Option):
                yield name, param


def _default(group: click.Group, command: str, param: click.Option):
    """The option's default as the command sees it; None where it declares none (click's UNSET)."""
    default = param.get_default(click.Context(group.commands[command]))
    return None if default is getattr(click.core, "UNSET", None) else default


def _field_of(name: str, configs: tuple[type, ...]):
    for cls in configs:
        if name in cls.__dataclass_fields__:
            return cls, name
    return None


@pytest.mark.parametrize("command,param", list(_options(xmf)), ids=lambda x: getattr(x, "name", x))
def test_xmfnet_options_give_their_fields_defaults(command, param):
    """A field option gives its field's default (a TrainConfig field's: None, the recipe decides)
    and help; any other option named as a config field has that field's default too."""
    target = param.target if isinstance(param, FieldOption) else _field_of(param.name, XMF_CONFIGS)
    default = _default(xmf, command, param)
    if target is None or (default is None and not isinstance(param, FieldOption)):
        return  # not a field's option, or one that declares no default (the library's applies)
    cls, name = target
    expected = None if cls is TrainConfig else default_of(cls, name)
    assert default == expected, (f"xmfnet {command} {param.opts[0]}: default {default!r}, "
                                 f"{cls.__name__}.{name} has {expected!r}")
    if isinstance(param, FieldOption):
        assert param.help.startswith(help_of(cls, name))


def test_every_xmfnet_option_of_a_train_config_field_is_a_field_option():
    """The training options of the recipe's fields say what the recipes give, from RECIPES."""
    train = xmf.commands["train"]
    epochs = next(p for p in train.params if p.name == "epochs")
    assert isinstance(epochs, FieldOption) and "reference-code: 161 supervised, 201 weak" in epochs.help
    fields = {p.target for p in train.params if isinstance(p, FieldOption)}
    assert (TrainConfig, "batch_size") in fields and (DataSpec, "cache_gb") in fields


@pytest.mark.parametrize("command,param", [(c, p) for c, p in _options(vipc) if c in VIPC],
                         ids=lambda x: getattr(x, "name", x))
def test_vipc_options_give_their_fields_defaults(command, param):
    configs, renamed = VIPC[command]
    name, convert = renamed.get(param.name, (param.name, None))
    target, default = _field_of(name, configs), _default(vipc, command, param)
    if target is None or default is None:
        return  # not a field's option, or one that declares no default (the library's applies)
    cls, name = target
    expected = next(f.default if f.default is not dataclasses.MISSING else f.default_factory()
                    for f in dataclasses.fields(cls) if f.name == name)
    default = convert(default) if convert is not None else default
    assert default == expected, (f"vipc {command} {param.opts[0]}: default {default!r}, "
                                 f"{cls.__name__}.{name} has {expected!r}")


def test_vipc_corpus_options_give_build_corpus_defaults():
    """`vipc corpus` is a thin layer over build_corpus: an option named as one of its parameters
    gives that parameter's default."""
    params = inspect.signature(build_corpus).parameters
    checked = set()
    for command, param in _options(vipc):
        if command != "corpus" or param.name not in params or \
                params[param.name].default is inspect.Parameter.empty:
            continue
        default = _default(vipc, command, param)
        assert default == params[param.name].default, (
            f"vipc corpus {param.opts[0]}: default {default!r}, build_corpus has "
            f"{params[param.name].default!r}")
        checked.add(param.name)
    assert {"views", "test_only", "debs"} <= checked


def test_a_field_option_refuses_a_default_of_its_own():
    with pytest.raises(TypeError, match="DataSpec.workers"):
        field_option(DataSpec, "workers", default=3)


def test_a_second_default_fails_the_check():
    """An option declaring another default than its field's is caught."""
    stray = click.command()(click.option("--workers", default=3)(lambda workers: None)).params[0]
    with pytest.raises(AssertionError, match="DataSpec.workers has 2"):
        test_xmfnet_options_give_their_fields_defaults("eval", stray)
