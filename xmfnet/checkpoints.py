"""The authors' checkpoints <-> ours: reading, strict key mapping both ways, writing.

The reference code (github diegovalsesia/XMFnet) saves ``torch.save({"epoch",
"model_state_dict", "optimizer_state_dict", "loss"})`` of a module tree that differs from
ours in three ways, all handled by one table (:func:`reference_layout`):

* names: ``pc_encoder.conv1.0.weight`` is our ``point_encoder.conv1.conv.weight``,
  ``cross_attn1`` / ``layer_norm1`` are our ``fusion.blocks.0.attn`` / ``.norm``, ...;
* 1x1 convolutions: their ``(O, I, 1, 1)`` / ``(O, I, 1)`` weights are our ``(O, I)``;
* the decoder: their 8 branch modules (``decoder.featmap.k``, ``decoder.pointgen.k``) are
  slices ``[k]`` of our stacked branch weights;
* the DGCNN's BatchNorms appear twice in their state dict (``pc_encoder.bn1.*`` and
  ``pc_encoder.conv1.1.*`` are one module): both names map to our one entry, must agree on
  import, and are both written on export.

Conversion is strict: every reference entry maps to exactly one of ours (or one branch slice
of it), every one of ours is covered, shapes and dtypes are checked, and the first entry that
does not fit is named in the error.
"""

from __future__ import annotations

import os
import pickle
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .config import WEAK_FUSION, XMFnetConfig, get_config
from .image_encoder import ResNetTrunk
from .modes import MODES, canonical_mode
from .nn import XMFnet

VARIANTS = tuple(MODES)  # the authors' two networks, named as the modes that train them
_BN_ENTRIES = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_ATTN_ENTRIES = ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")


class CheckpointError(ValueError):
    """A checkpoint file or state dict that cannot be read or does not fit the network."""


@dataclass(frozen=True)
class Entry:
    """One reference state-dict entry and where it lives in ours.

    ref_key: the reference's key; ours: our key; branch: index into our tensor's first
    dimension (decoder branches) or None for the whole tensor; unit_dims: trailing size-1
    dimensions the reference's tensor has beyond ours (1x1 conv kernels).
    """

    ref_key: str
    ours: str
    branch: int | None = None
    unit_dims: int = 0


def _bn(ref: str, ours: str, branch: int | None = None) -> list[Entry]:
    return [Entry(f"{ref}.{e}", f"{ours}.{e}", branch) for e in _BN_ENTRIES]


def _fusion_names(blocks: tuple[str, ...]) -> list[tuple[str, str]]:
    """Reference (attention, LayerNorm) module names of each fusion block.

    The supervised network numbers self and cross attentions separately from 1
    (cross_attn1, self_attn1, ..., layer_norm1..5); the weak one prepends self_attn0 /
    layer_norm0 and continues the same numbering. "skip" blocks are cross attentions there.
    """
    first = 0 if blocks[0] == "self" else 1
    count = {"self": first, "cross": 1}
    names = []
    for i, kind in enumerate(blocks):
        kind = "self" if kind == "self" else "cross"
        names.append((f"{kind}_attn{count[kind]}", f"layer_norm{i + first}"))
        count[kind] += 1
    return names


def reference_layout(config: XMFnetConfig) -> list[Entry]:
    """Every reference state-dict entry of the network ``config`` describes, in the
    reference's own order, with its place in our state dict."""
    out: list[Entry] = []
    pe, enc = "pc_encoder", "point_encoder"
    ours_bn = [f"{enc}.conv{i}.bn" for i in range(1, 5)] + [f"{enc}.head.bn"]
    for i, ours in enumerate(ours_bn, 1):  # DGCNN registers bn1..bn5 before its Sequentials
        out += _bn(f"{pe}.bn{i}", ours)
    for stage in ("conv1", "conv2", "pool1", "conv3", "pool2", "conv4", "conv5"):
        if stage.startswith("pool"):
            out += [Entry(f"{pe}.{stage}.score_layer.weight", f"{enc}.{stage}.score.weight", unit_dims=2),
                    Entry(f"{pe}.{stage}.score_layer.bias", f"{enc}.{stage}.score.bias")]
        else:
            ours = f"{enc}.head" if stage == "conv5" else f"{enc}.{stage}"
            out.append(Entry(f"{pe}.{stage}.0.weight", f"{ours}.conv.weight", unit_dims=1 if stage == "conv5" else 2))
            out += _bn(f"{pe}.{stage}.1", f"{ours}.bn")
    if not config.unimodal:
        trunk = ResNetTrunk(config.image_widths, config.image_blocks).state_dict()
        base = {"conv1": "0", "bn1": "1", "layer1": "4", "layer2": "5", "layer3": "6"}
        for key in trunk:
            head, rest = key.split(".", 1)
            out.append(Entry(f"im_encoder.base.{base[head]}.{rest}", f"image_encoder.backbone.{key}"))
    for i, (attn, norm) in enumerate(_fusion_names(config.fusion_blocks)):
        out += [Entry(f"{attn}.{e}", f"fusion.blocks.{i}.attn.{e}") for e in _ATTN_ENTRIES]
        out += [Entry(f"{norm}.{e}", f"fusion.blocks.{i}.norm.{e}") for e in ("weight", "bias")]
    n_map, n_att = len(config.decoder_mlp) + 1, len(config.decoder_attention) + 1
    for k in range(config.decoder_branches):
        ref = f"decoder.featmap.{k}"
        for j in range(n_map):
            out += [Entry(f"{ref}.fc{j + 1}.{e}", f"decoder.mapping.{j}.{e}", k) for e in ("weight", "bias")]
        for j in range(n_map):
            out += _bn(f"{ref}.bn{j + 1}", f"decoder.mapping_bn.{j}", k)
    for k in range(config.decoder_branches):
        ref = f"decoder.pointgen.{k}"
        for j in range(n_att):
            out += [Entry(f"{ref}.conv{j + 1}.weight", f"decoder.attention.{j}.weight", k, 1),
                    Entry(f"{ref}.conv{j + 1}.bias", f"decoder.attention.{j}.bias", k)]
        for j in range(n_att - 1):
            out += _bn(f"{ref}.bn{j + 1}", f"decoder.attention_bn.{j}", k)
        out += [Entry(f"{ref}.conv{n_att + 1}.weight", "decoder.out.weight", k, 1),
                Entry(f"{ref}.conv{n_att + 1}.bias", "decoder.out.bias", k)]
    return out


def _slot(state: dict[str, torch.Tensor], entry: Entry) -> torch.Tensor:
    tensor = state[entry.ours]
    return tensor if entry.branch is None else tensor[entry.branch]


def _ref_shape(slot: torch.Tensor, entry: Entry) -> tuple[int, ...]:
    return tuple(slot.shape) + (1,) * entry.unit_dims


def _check_coverage(layout: list[Entry], template: dict[str, torch.Tensor]) -> None:
    covered = {e.ours for e in layout}
    extra = [k for k in template if k not in covered]
    if extra:
        raise CheckpointError(f"{extra[0]}: this network's entry has no counterpart in the reference "
                              f"network (is it a preset of the authors' structure?)")


def from_reference(ref_state: dict[str, torch.Tensor], config: XMFnetConfig) -> dict[str, torch.Tensor]:
    """Our state dict for ``XMFnet(config)`` from a reference state dict (strict).

    Args:
        ref_state: the reference's ``model_state_dict`` (no ``module.`` prefix).
        config: the network it holds, e.g. ``get_config("paper")``.
    Raises:
        CheckpointError naming the first entry that is unexpected, missing, of another
        shape or dtype, or (for the duplicated BatchNorms) disagreeing with its twin.
    """
    layout = reference_layout(config)
    template = XMFnet(config).state_dict()
    _check_coverage(layout, template)
    by_key = {e.ref_key: e for e in layout}
    for key in ref_state:
        if key not in by_key:
            raise CheckpointError(f"{key}: unexpected entry for the {_describe(config)} network")
    out = {k: torch.empty_like(v) for k, v in template.items()}
    filled: dict[tuple[str, int | None], str] = {}
    for entry in layout:
        if entry.ref_key not in ref_state:
            raise CheckpointError(f"{entry.ref_key}: missing from the checkpoint ({_describe(config)} network)")
        value = ref_state[entry.ref_key]
        slot = _slot(out, entry)
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{entry.ref_key}: expected a tensor, got {type(value).__name__}")
        if tuple(value.shape) != _ref_shape(slot, entry):
            raise CheckpointError(f"{entry.ref_key}: shape {tuple(value.shape)}, the {_describe(config)} "
                                  f"network needs {_ref_shape(slot, entry)}")
        if value.dtype.is_floating_point != slot.dtype.is_floating_point:
            raise CheckpointError(f"{entry.ref_key}: dtype {value.dtype}, expected {slot.dtype}")
        value = value.reshape(slot.shape).to(slot.dtype)
        twin = filled.get((entry.ours, entry.branch))
        if twin is not None:
            if not torch.equal(slot, value):
                raise CheckpointError(f"{entry.ref_key}: differs from {twin}, which is the same module "
                                      "in the reference network")
            continue
        slot.copy_(value)
        filled[(entry.ours, entry.branch)] = entry.ref_key
    return out


def to_reference(state: dict[str, torch.Tensor], config: XMFnetConfig) -> OrderedDict[str, torch.Tensor]:
    """The reference state dict (their keys, order and shapes) of our ``XMFnet(config)``
    state dict; the duplicated DGCNN BatchNorm names share one tensor, as in theirs."""
    layout = reference_layout(config)
    _check_coverage(layout, state)
    out: OrderedDict[str, torch.Tensor] = OrderedDict()
    made: dict[tuple[str, int | None], torch.Tensor] = {}
    for entry in layout:
        if entry.ours not in state:
            raise CheckpointError(f"{entry.ours}: missing from the state dict")
        key = (entry.ours, entry.branch)
        if key not in made:
            slot = _slot(state, entry)
            made[key] = slot.detach().reshape(_ref_shape(slot, entry)).clone()
        out[entry.ref_key] = made[key]
    return out


def _describe(config: XMFnetConfig) -> str:
    kind = "weakly supervised" if config.fusion_blocks == WEAK_FUSION else "supervised"
    return f"{kind}{' unimodal' if config.unimodal else ''}"


# ----------------------------------------------------------------------------- files


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint file safely (``torch.load(weights_only=True)``: tensors, numbers,
    strings and containers only; a pickle that asks for anything else is refused, never run).
    """
    path = Path(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        detail = text.split("WeightsUnpickler error:", 1)[-1].strip().splitlines()
        detail = detail[0].strip() if detail else type(e).__name__
        if "Unsupported global" not in text:
            raise CheckpointError(f"{path}: not a readable torch checkpoint ({detail})") from None
        raise CheckpointError(f"{path}: refused to unpickle: it holds Python objects other than tensors "
                              f"and plain containers ({detail}). Loading them could run code; if you "
                              "trust the file, re-save its state dict alone (torch.save(sd, ...)).") from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({first})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict, found {type(obj).__name__}")
    return obj


def is_ours(obj: dict[str, Any]) -> bool:
    """A checkpoint written by this package (training or ``import-checkpoint``)."""
    return "model_config" in obj and isinstance(obj.get("model"), dict)


def reference_state_dict(obj: dict[str, Any], path: str | os.PathLike = "checkpoint") -> dict[str, torch.Tensor]:
    """The model state dict inside a reference checkpoint: ``model_state_dict`` (their
    training script), ``model`` or ``state_dict``, or the dict itself; a DataParallel
    ``module.`` prefix is removed."""
    for wrapper in ("model_state_dict", "model", "state_dict"):
        if isinstance(obj.get(wrapper), dict):
            obj = obj[wrapper]
            break
    if not obj or not all(isinstance(k, str) for k in obj):
        raise CheckpointError(f"{path}: no state dict found")
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def detect_variant(ref_state: dict[str, torch.Tensor]) -> str:
    """"weak" when the state dict has the weak network's extra first attention block."""
    return "weak" if any(k.startswith("self_attn0.") for k in ref_state) else "supervised"


def reference_configs(variant: str, unimodal: bool = False) -> list[XMFnetConfig]:
    """The networks a reference-format file of a variant may hold, the authors' own first:
    ``paper`` / ``paper-weak``, then ``small`` / ``small-weak`` (the same structure scaled
    down, which ``export-checkpoint`` writes in their layout too)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    mode = MODES[variant]
    return [get_config(mode.preset(size), unimodal=unimodal) for size in ("paper", "small", "small-2048")]


def reference_config(variant: str, unimodal: bool = False) -> XMFnetConfig:
    """The authors' network of a variant: the ``paper`` or ``paper-weak`` preset."""
    return reference_configs(variant, unimodal)[0]


def import_reference(path: str | os.PathLike, variant: str = "auto",
                     obj: dict[str, Any] | None = None) -> tuple[XMFnetConfig, dict[str, torch.Tensor], dict]:
    """Read a reference checkpoint file and convert it.

    Args:
        path: the file (their ``torch.save`` dict, or a bare state dict).
        variant: "auto" (detected from the keys), "supervised" or "weak" (or its former
            spelling "weakly", see :func:`xmfnet.config.canonical_mode`).
        obj: the already loaded file contents, to avoid reading it twice.
    Returns:
        (config, our state dict, info) with info = {"variant", "epoch"} (epoch None when absent).
    Raises:
        CheckpointError naming the file and the first entry that does not fit the authors'
        network of that variant (nor its small counterpart).
    """
    obj = read_checkpoint(path) if obj is None else obj
    ref = reference_state_dict(obj, path)
    variant = detect_variant(ref) if variant == "auto" else canonical_mode(variant)
    unimodal = not any(k.startswith("im_encoder.") for k in ref)
    first_error = None
    for config in reference_configs(variant, unimodal):
        try:
            state = from_reference(ref, config)
            break
        except CheckpointError as e:
            first_error = first_error or e
    else:
        raise CheckpointError(f"{path}: {first_error}") from None
    epoch = obj.get("epoch") if isinstance(obj.get("epoch"), int) else None
    return config, state, {"variant": variant, "epoch": epoch}


def load_any(path: str | os.PathLike) -> tuple[XMFnetConfig, dict[str, torch.Tensor], dict]:
    """Config, our state dict and info from either kind of checkpoint (ours or the
    reference's, detected); info["source"] is "xmfnet" or "reference"."""
    obj = read_checkpoint(path)
    if is_ours(obj):
        try:
            config = XMFnetConfig.from_dict(obj["model_config"])
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: unreadable model_config ({e})") from None
        return config, obj["model"], {"source": "xmfnet", "epoch": obj.get("epoch")}
    config, state, info = import_reference(path, obj=obj)
    return config, state, {"source": "reference", **info}


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` to ``path`` via a temporary file in the same folder and ``os.replace``,
    so a crash never leaves a truncated checkpoint behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_model_file(path: str | os.PathLike, config: XMFnetConfig, state: dict[str, torch.Tensor],
                    **extra: Any) -> None:
    """Write ``{"model", "model_config", **extra}``, the file ``xmfnet.inference.load_model``
    reads (atomically: a temporary file then a rename)."""
    atomic_torch_save({"model": state, "model_config": config.to_dict(), **extra}, Path(path))


def export_reference(path: str | os.PathLike, config: XMFnetConfig, state: dict[str, torch.Tensor],
                     epoch: int | None = None) -> None:
    """Write a file the authors' code loads: ``{"epoch", "model_state_dict"}`` with their keys
    (their eval script reads ``torch.load(f)["model_state_dict"]``)."""
    atomic_torch_save({"epoch": epoch if epoch is not None else 0,
                       "model_state_dict": to_reference(state, config)}, Path(path))
