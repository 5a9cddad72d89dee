"""The bundled pretrained weights: each ``<name>.pt`` (``{"model", "model_config", ...}``, what
``xmfnet.inference.load_model`` reads) with its model card ``<name>.json`` (data and seeds, the
command that made it, steps, wall time, machine, metrics, sha256 of the weights file) and its
training log ``<name>.metrics.jsonl``. Made by ``tools/pretrain/pretrain.py``.

``xmfnet eval --checkpoint NAME`` and ``xmfnet complete --checkpoint NAME`` take these names
wherever they take a checkpoint path.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def names() -> list[str]:
    """The bundled models, by name (those with a card and a weights file)."""
    return sorted(p.stem for p in HERE.glob("*.json") if (HERE / f"{p.stem}.pt").is_file())


def card(name: str) -> dict[str, Any]:
    """The model card of a bundled model."""
    return json.loads((HERE / f"{name}.json").read_text())


def trained_on(name: str) -> str:
    """``"open"`` for a model trained on the open corpus (docs/CORPUS.md; its card's data names
    the corpus), else ``"procedural"``: which test split its model card's numbers are on."""
    return "open" if "corpus" in card(name)["data"] else "procedural"


def weights_path(name: str) -> Path:
    """The bundled weights file of a model (a :func:`xmfnet.checkpoints.save_model_file` file)."""
    return HERE / f"{name}.pt"


def resolve(checkpoint: str | os.PathLike) -> Path:
    """A checkpoint argument as a file: an existing path as given, else a bundled model's name.

    Raises ``FileNotFoundError`` naming the argument and the bundled names when it is neither.
    """
    path = Path(checkpoint)
    if path.exists():
        return path
    if str(checkpoint) in names():
        return weights_path(str(checkpoint))
    bundled = ", ".join(names()) or "none"
    raise FileNotFoundError(f"{checkpoint}: no such file, nor a bundled model (bundled: {bundled})")


def probe_path(name: str) -> Path:
    """``<name>.probe.npy``: the model's output on :func:`probe_input`, (1, 2048, 3) float32,
    stored when the weights were bundled so that a change of the network code that alters
    what the weights compute is caught (tests/xmfnet/test_pretrained.py)."""
    return HERE / f"{name}.probe.npy"


def probe_input(config) -> tuple[Any, Any]:
    """A fixed input made without random numbers: a partial of ``config.num_points`` points
    (a lit half of a squashed sphere, (1, N, 3) float) and a smooth colour image ((1, 3, S, S)
    float in [0, 1], S = ``config.image_size``)."""
    import torch

    n = config.num_points
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - i / n  # a Fibonacci half-sphere, z in (0, 1)
    r = torch.sqrt(1 - z * z)
    phi = i * torch.pi * (3 - 5 ** 0.5)
    partial = torch.stack([0.8 * r * torch.cos(phi), 0.5 * r * torch.sin(phi), 0.6 * z], -1)
    s = config.image_size
    yy, xx = torch.meshgrid(torch.linspace(0, 1, s, dtype=torch.float64),
                            torch.linspace(0, 1, s, dtype=torch.float64), indexing="ij")
    image = torch.stack([xx, yy, 0.5 * (1 + torch.cos(6 * xx * yy))])
    return partial.float()[None], image.float()[None]
