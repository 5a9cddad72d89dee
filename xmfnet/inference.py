"""Load a trained model from a checkpoint and complete single shapes."""

from __future__ import annotations

import os

import numpy as np
import torch

from . import pretrained
from .checkpoints import CheckpointError, load_any
from .nn import XMFnet


def load_model(checkpoint: str | os.PathLike, device: str | torch.device = "cpu") -> XMFnet:
    """Model (eval mode) from any checkpoint: a training checkpoint or ``{"model",
    "model_config"}`` file of ours, the authors' (supervised or weakly supervised,
    detected from its keys and converted by :mod:`xmfnet.checkpoints`), or the name of a
    bundled model (:mod:`xmfnet.pretrained`, e.g. ``procedural-small-2048in``).

    Read with ``torch.load(weights_only=True)``; the architecture comes from the file, so no
    preset needs to be given. Raises ``xmfnet.checkpoints.CheckpointError`` for a file that
    is neither, or for a name that is neither a file nor a bundled model.
    """
    try:
        checkpoint = pretrained.resolve(checkpoint)
    except FileNotFoundError as e:
        raise CheckpointError(str(e)) from None
    config, state, _ = load_any(checkpoint)
    model = XMFnet(config)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def _image_tensor(image: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(H, W, 3|4) uint8 / float numpy (RGB[A]) or (3, H, W) float tensor -> (1, 3, H, W) float in [0, 1]."""
    if isinstance(image, np.ndarray):
        arr = image[..., :3]
        arr = arr.astype(np.float32) / 255.0 if arr.dtype == np.uint8 else arr.astype(np.float32)
        return torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1).unsqueeze(0)
    if image.dim() != 3 or image.shape[0] != 3:
        raise ValueError(f"expected a (3, H, W) image tensor, got {tuple(image.shape)}")
    return image.float().unsqueeze(0)


@torch.no_grad()
def complete(
    model: XMFnet | str | os.PathLike,
    partial: np.ndarray | torch.Tensor,
    image: np.ndarray | torch.Tensor | None = None,
    device: str | torch.device | None = None,
) -> torch.Tensor:
    """Complete one partial cloud.

    The partial must be in the frame and scale the model was trained on (for
    ShapeNet-ViPC: the image view's frame, unit-sphere normalised). Partials with fewer
    than ``num_points`` points are tiled up to it, as the reference loader repeats points.

    Args:
        model: an :class:`XMFnet` or a checkpoint path (see :func:`load_model`).
        partial: (N, 3) float.
        image: (H, W, 3|4) numpy RGB[A] (uint8 or float in [0, 1]) or (3, H, W) float
            tensor in [0, 1]; None for a unimodal model. Resized by the model.
        device: where to run (default: the model's device, CPU for a path).

    Returns:
        (N_out, 3) float32 CPU tensor, N_out = ``config.output_points`` (2048 for paper).
    """
    if not isinstance(model, XMFnet):
        model = load_model(model, device or "cpu")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model = model.to(device).eval()
    pts = torch.as_tensor(np.asarray(partial, dtype=np.float32) if not isinstance(partial, torch.Tensor) else partial)
    pts = pts.float()
    if pts.dim() != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"expected a non-empty (N, 3) partial cloud, got {tuple(pts.shape)}")
    n = model.config.num_points
    if pts.shape[0] < n:
        pts = pts.repeat(-(-n // pts.shape[0]), 1)[:n]
    img = None
    if not model.config.unimodal:
        if image is None:
            raise ValueError("this model is multimodal and needs an image")
        img = _image_tensor(image).to(device)
    return model(pts.unsqueeze(0).to(device), img)[0].float().cpu()
