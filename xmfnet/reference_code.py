"""Run the authors' XMFnet networks (a checkout of github diegovalsesia/XMFnet) on a CPU.

Used by the parity checks (``tools/check/``) and the benchmarks (``tools/bench/train.py``,
``tools/bench/loader.py``); nothing of theirs is part of this project. Their forward passes need
three things a CPU-only machine lacks, and this module supplies them without editing their
checkout:

* their ``get_graph_feature`` builds index offsets on ``torch.device('cuda')``: the sources are
  copied to a temporary folder with that device replaced by the input tensor's;
* the compiled ``fps`` and ``chamfer_distance`` extensions: naive PyTorch stand-ins (FPS
  from index 0, the CUDA kernel's convention: :func:`xmfnet.ops._farthest_point_loop`, K steps
  of tensor ops; brute-force nearest neighbours, returning what the extension their module
  loads returns: squared distances and indices for the weakly supervised code's, squared
  distances only for the supervised code's);
* the weak network imports its PyTorch3D renderer module and plotting / summary libraries
  (matplotlib, scipy.io, torchsummary), none used by ``forward``: stubs where not installed.

torchvision must be installed (their image encoder is ``torchvision.models.resnet18``).
"""

from __future__ import annotations

import importlib
import shutil
import sys
import tempfile
import types
from pathlib import Path

import torch

from .ops import _farthest_point_loop

# Their modules, relative to the checkout: (source, copied to) per variant.
_SOURCES = {
    "supervised": ["model.py", "config.py", "encoder_dgcnn/dgcnn.py", "encoder_image/resnet.py",
                   "decoder/dec_net.py", "decoder/utils/utils.py"],
    "weak": ["weakly_supervised/model.py", "weakly_supervised/config.py", "encoder_dgcnn/dgcnn.py",
               "encoder_image/resnet.py", "weakly_supervised/decoder/dec_net.py",
               "weakly_supervised/decoder/utils/utils.py"],
}
_THEIR_MODULES = ("model", "config", "encoder_dgcnn", "encoder_image", "decoder", "renderer", "fps",
                  "chamfer_distance")


def naive_fps_indices(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, N, 3) -> (B, npoint) int32 farthest point sampling indices, start at index 0."""
    idx = torch.zeros(xyz.shape[0], npoint, dtype=torch.long, device=xyz.device)
    _farthest_point_loop(xyz, torch.zeros(xyz.shape[0], dtype=torch.long, device=xyz.device), idx)
    return idx.int()


def _fps_module() -> types.ModuleType:
    mod = types.ModuleType("fps")
    mod.furthest_point_sample = lambda xyz, npoint: naive_fps_indices(xyz.detach(), npoint)
    # (B, C, N) features, (B, npoint) indices -> (B, C, npoint)
    mod.gather_operation = lambda feat, idx: feat.gather(2, idx.long().unsqueeze(1).expand(-1, feat.shape[1], -1))
    return mod


def _chamfer_module(indices: bool = True) -> types.ModuleType:
    class ChamferDistance(torch.nn.Module):
        """Squared nearest distances both ways and (``indices``) their indices, brute force, as
        the CUDA extension returns them: (B, N, 3), (B, M, 3) -> (B, N), (B, M)[, (B, N),
        (B, M)]. The differences are taken coordinate by coordinate, as the kernel does."""

        def forward(self, a, b):
            d = ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)
            (d1, i1), (d2, i2) = d.min(2), d.min(1)
            return (d1, d2, i1.int(), i2.int()) if indices else (d1, d2)

    mod = types.ModuleType("chamfer_distance")
    mod.ChamferDistance = ChamferDistance
    return mod


def _renderer_module() -> types.ModuleType:
    mod = types.ModuleType("renderer")

    class Renderer:  # imported by their weak model.py, never used by forward
        def __init__(self, *args, **kwargs):
            raise RuntimeError("the reference renderer (PyTorch3D) is not available here")

    mod.Renderer = Renderer
    return mod


_PLOTTING = ("torchsummary", "scipy", "scipy.io", "matplotlib", "matplotlib.pyplot", "matplotlib.cm",
             "mpl_toolkits", "mpl_toolkits.mplot3d")


def _placeholder_module(name: str) -> types.ModuleType:
    """A module whose every attribute is a do-nothing callable (for imports never used)."""
    mod = types.ModuleType(name)
    mod.__path__ = []  # a package, so submodule imports resolve to the other stubs
    mod.__getattr__ = lambda attr: (lambda *args, **kwargs: None)
    return mod


def _stub_missing_plotting() -> None:
    import importlib.util

    missing = {name.split(".")[0] for name in _PLOTTING
               if name.split(".")[0] not in sys.modules and importlib.util.find_spec(name.split(".")[0]) is None}
    for name in _PLOTTING:
        if name.split(".")[0] in missing:
            sys.modules[name] = _placeholder_module(name)


def _import_from_copy(reference_dir: str | Path, sources: list[str], module: str,
                      chamfer_indices: bool = True):
    """Import ``module`` from a temporary copy of their ``sources`` (paths relative to the
    checkout; a leading ``weakly_supervised/`` is dropped), with the stand-ins installed
    (``chamfer_indices``: which Chamfer extension's return values, see the module docstring)."""
    root = Path(reference_dir)
    import warnings

    warnings.filterwarnings("ignore", message=".*(pretrained|weights).*", category=UserWarning)
    try:
        import torchvision  # noqa: F401
    except ImportError as e:
        raise ImportError("the reference code needs torchvision (pip install torchvision)") from e
    for name in list(sys.modules):
        if name.split(".")[0] in _THEIR_MODULES + ("dataloader",):
            del sys.modules[name]
    tmp = Path(tempfile.mkdtemp(prefix="xmfnet-ref-"))
    for rel in sources:
        src = root / rel
        if not src.is_file():
            raise FileNotFoundError(f"{src}: not found; is {root} a checkout of diegovalsesia/XMFnet?")
        dst = tmp / rel.removeprefix("weakly_supervised/")
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_text(src.read_text().replace("torch.device('cuda')", "x.device"))
    sys.modules.update(fps=_fps_module(), chamfer_distance=_chamfer_module(chamfer_indices),
                       renderer=_renderer_module())
    _stub_missing_plotting()
    sys.path.insert(0, str(tmp))
    try:
        return importlib.import_module(module)
    finally:
        sys.path.remove(str(tmp))
        shutil.rmtree(tmp, ignore_errors=True)


def load_reference_dataset(reference_dir: str | Path):
    """Their supervised training loader's class, ``dataloader.ViPCDataLoader`` (list file,
    dataset root, status) -> (image, gt, 3,500-point partial) items."""
    return _import_from_copy(reference_dir, ["dataloader.py", "config.py", "decoder/utils/utils.py"],
                             "dataloader").ViPCDataLoader


def load_reference_eval(reference_dir: str | Path):
    """The supervised code's utilities as their ``eval.py`` uses them, with the stand-ins:
    ``farthest_point_sample(xyz (B, N, 3), n) -> (B, n, 3)``, ``L2_ChamferEval_1000`` (the
    batch's mean squared distances both ways, summed, x 1000) and ``F1Score`` (per cloud,
    threshold 0.001 on squared distances), from ``decoder/utils/utils.py``."""
    return _import_from_copy(reference_dir, ["decoder/utils/utils.py"], "decoder.utils.utils",
                             chamfer_indices=False)


def load_reference_network(reference_dir: str | Path, variant: str) -> torch.nn.Module:
    """A fresh instance of their ``Network`` ("supervised" or "weak"), default init.

    Raises FileNotFoundError when the checkout lacks a file, ImportError without torchvision.
    """
    return _import_from_copy(reference_dir, _SOURCES[variant], "model").Network()


def load_reference_losses(reference_dir: str | Path):
    """The weak training code's loss module (``weakly_supervised/decoder/utils/utils.py``:
    ``calc_dcd``, ``L2_ChamferLoss_weighted``, ...) with the naive Chamfer stand-in, and the
    11 x 11 LoG matrix written in ``weakly_supervised/train.py``, as (module, (11, 11) tensor)."""
    import re

    utils = _import_from_copy(reference_dir, ["weakly_supervised/decoder/utils/utils.py"], "decoder.utils.utils")
    text = (Path(reference_dir) / "weakly_supervised/train.py").read_text()
    rows = re.search(r"np\.mat\('([^']*)'\)", text).group(1).split(";")
    kernel = torch.tensor([[float(v) for v in row.split(",")] for row in rows])
    return utils, kernel


def reference_forward(net: torch.nn.Module, partial: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Their forward on our layout: partial (B, N, 3), image (B, 3, H, W) -> (B, 2048, 3)."""
    return net(partial.transpose(1, 2).contiguous(), image)
