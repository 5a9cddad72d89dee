"""Command-line options made from config dataclass fields: each option's default and help text are
its field's (``xmfnet.config.knob``), declared once there; and the options' value types.

:func:`field_option` makes the option; :func:`field_values` collects, after parsing, the values of
one dataclass's options, keyed by field name, to build it. A ``TrainConfig`` field's option gives
None unless it is passed: the recipe (``xmfnet.config.RECIPES``) and then ``TrainConfig`` decide,
and its help says what they give.
"""

from __future__ import annotations

from typing import Any

import click

from .config import RECIPES, TrainConfig, default_of, help_of
from .modes import MODES, canonical_mode


class FieldOption(click.Option):
    """A click option for one config field; ``target`` is (the dataclass, the field's name)."""

    def __init__(self, *args: Any, target: tuple[type, str], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.target = target


class Categories(click.ParamType):
    """Comma-separated category names or synset ids -> a sorted tuple of synsets."""

    name = "categories"

    def convert(self, value, param, ctx):
        from vipcdata.storage.tree import resolve_categories

        if isinstance(value, tuple) or not value:
            return tuple(value or ())
        try:
            return tuple(sorted(resolve_categories(value.split(","))))
        except ValueError as e:
            self.fail(str(e), param, ctx)


class IntList(click.ParamType):
    """Comma-separated integers -> a tuple ('' for none)."""

    name = "integers"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            return tuple(int(x) for x in value.split(",") if x.strip())
        except ValueError:
            self.fail(f"expected integers separated by commas, got {value!r}", param, ctx)


class ModeChoice(click.Choice):
    """``--mode`` (one of ``xmfnet.config.MODES``) and ``--variant`` (``extra`` first); the former
    spelling "weakly" (recorded commands, runs started before the rename) is read as "weak"."""

    def __init__(self, extra: tuple[str, ...] = ()):
        super().__init__([*extra, *MODES])

    def convert(self, value, param, ctx):
        return super().convert(canonical_mode(value), param, ctx)


def _shown(value: Any) -> str:
    if isinstance(value, tuple):
        return ",".join(map(str, value)) if value else "none"
    return str(value)


def recipe_default(name: str) -> str:
    """What the recipes give ``TrainConfig`` field ``name``, e.g. "paper: 200; reference-code:
    161 supervised, 201 weak"; "" when no recipe sets it."""
    if not any(name in dict(getattr(r, mode)) for r in RECIPES.values() for mode in MODES):
        return ""
    parts = []
    for key, recipe in RECIPES.items():
        values = {mode: _shown(dict(getattr(recipe, mode)).get(name, default_of(TrainConfig, name)))
                  for mode in MODES}
        if len(set(values.values())) == 1:
            parts.append(f"{key}: {next(iter(values.values()))}")
        else:
            parts.append(f"{key}: " + ", ".join(f"{v} {mode}" for mode, v in values.items()))
    return "; ".join(parts)


def field_option(cls: type, name: str, *decls: str, extra_help: str = "", **kwargs: Any):
    """A click option for field ``name`` of dataclass ``cls``, named ``--<name>`` unless ``decls``
    say otherwise, with the field's default, help (``extra_help`` appended: a syntax the command
    line adds) and choices. Other click arguments pass through; ``default`` is refused (it is the
    field's). Flags: ``is_flag=True`` or a ``--on/--off`` declaration."""
    if "default" in kwargs:
        raise TypeError(f"{cls.__name__}.{name}: an option's default is its field's")
    default, choices = default_of(cls, name), cls.__dataclass_fields__[name].metadata.get("choices")
    if choices is not None:
        kwargs.setdefault("type", click.Choice(choices))
    text = " ".join(t for t in (kwargs.pop("help", None) or help_of(cls, name), extra_help) if t)
    if cls is TrainConfig:  # None unless given: the recipe's value, else the config's default
        given = recipe_default(name)
        text += f"  [default: {f'the recipe: {given}' if given else _shown(default)}]"
        if "type" not in kwargs and type(default) in (int, float, str):
            kwargs["type"] = type(default)
        default = None
    elif default is not None and not kwargs.get("is_flag") and not any("/" in d for d in decls):
        kwargs.setdefault("show_default", True)
    return click.option(*(decls or (f"--{name.replace('_', '-')}",)), cls=FieldOption,
                        target=(cls, name), default=default, help=text, **kwargs)


def field_values(ctx: click.Context, cls: type) -> dict[str, Any]:
    """The parsed values of ``ctx``'s options for ``cls``'s fields, by field name; a
    ``TrainConfig`` field's only where given."""
    values = {p.target[1]: ctx.params[p.name] for p in ctx.command.params
              if isinstance(p, FieldOption) and p.target[0] is cls}
    return {k: v for k, v in values.items() if v is not None} if cls is TrainConfig else values


def option_names(command: click.Command) -> dict[str, str]:
    """Field name -> the option it comes from, for ``command``'s field options."""
    return {p.target[1]: p.opts[0] for p in command.params if isinstance(p, FieldOption)}
