"""The losses of a training step: supervised, and the weak mode's L_PC and L_I (paper section 3.2).

Each objective takes a batch dict (the loaders' contract, see :mod:`xmfnet.train`) and returns the
loss to back-propagate with its terms as detached 0-d tensors on the device: reading them
(``.item()``) waits for the device, which the trainer does on logging steps only.

The weak mode's augmentations are injected callables (the project's live in ``vipcdata.augment``),
driven by the trainer's CPU ``torch.Generator`` (seeded per rank, saved in checkpoints); they get
the batch tensors wherever the loader put them, so they draw random numbers on the CPU and move
them if needed::

    resample(partial (B, N, 3), generator) -> (input (B, N', 3), pseudo_gt (B, M, 3))
    mixup(batch: dict, generator) -> dict   # same keys and shapes; mixes "partial", "gt", "image"
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F

from vipcdata.cameras import scale_intrinsics

from .config import TrainConfig
from .losses import (
    chamfer_l1,
    density_aware_chamfer,
    rendering_loss,
    rendering_loss_mse,
    soft_fscore_loss,
    weighted_chamfer,
)
from .ops import nearest_neighbours
from .render import render_silhouette

Batch = dict[str, Any]
Resample = Callable[[torch.Tensor, torch.Generator], tuple[torch.Tensor, torch.Tensor]]
Mixup = Callable[[Batch, torch.Generator], Batch]
Terms = tuple[torch.Tensor, dict[str, torch.Tensor]]


def _slice_batch(batch: Batch, sl: slice) -> Batch:
    """Rows ``sl`` of every tensor / list entry of a batch."""
    return {k: (v[sl] if isinstance(v, (torch.Tensor, list, tuple)) else v) for k, v in batch.items()}


class Objectives:
    """The step losses of one training configuration.

    Args:
        config: the losses' options (``TrainConfig``: mode, weights, distances, renderer).
        predict: ``(partial (B, N, 3), image (B, 3, S, S) or None) -> (B, M, 3) float32`` on the
            device (the trainer's network under its autocast).
        to_device: moves a CPU or device tensor to the device the predictions are on.
        resample, mixup: the weak mode's augmentations (module docstring); None in supervised mode.
        generator: the CPU generator the augmentations draw from.
    """

    def __init__(self, config: TrainConfig, predict: Callable[[torch.Tensor, torch.Tensor | None], torch.Tensor],
                 to_device: Callable[[torch.Tensor], torch.Tensor], resample: Resample | None,
                 mixup: Mixup | None, generator: torch.Generator):
        if config.training_mode.augments and (resample is None or mixup is None):
            raise ValueError("weak mode needs the resample and mixup augmentations")
        self.config = config
        self.predict = predict
        self.to_device = to_device
        self.resample = resample
        self.mixup = mixup
        self.generator = generator

    def __call__(self, phase: str, batch: Batch) -> Terms:
        """The loss of a step in ``phase``: "supervised", "pc" (L_PC) or "image" (L_I)."""
        return {"supervised": self.supervised, "pc": self.point_cloud, "image": self.image}[phase](batch)

    def supervised(self, batch: Batch) -> Terms:
        """L1 Chamfer of the prediction to the GT, plus ``supervised_dcd`` x the density-aware
        Chamfer and ``supervised_fscore`` x the soft F-score loss when those weights are set."""
        pred = self.predict(batch["partial"], batch.get("image"))
        gt = self.to_device(batch["gt"])
        cfg = self.config
        nn = nearest_neighbours(pred, gt)  # one sweep for every term
        cd = chamfer_l1(pred, gt, nn=nn)
        loss, terms = cd, {"cd_l1": cd.detach()}
        if cfg.supervised_dcd:
            dcd = density_aware_chamfer(pred, gt, cfg.dcd_alpha, cfg.dcd_squared, cfg.dcd_count_power,
                                        cfg.dcd_target_weight, cfg.dcd_size_factor, cfg.dcd_count_eps, nn=nn)
            loss, terms["dcd"] = loss + cfg.supervised_dcd * dcd, dcd.detach()
        if cfg.supervised_fscore:
            soft_f = soft_fscore_loss(pred, gt, softness=cfg.fscore_softness, nn=nn)
            loss, terms["soft_f"] = loss + cfg.supervised_fscore * soft_f, soft_f.detach()
        return loss, terms

    def weak_inputs(self, batch: Batch, resample: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, int]:
        """Network inputs, pseudo-GTs and images of a weak-mode step, and where the original
        samples start in them: ``weak_batch="half"`` mixes the first B // 2 samples among
        themselves and keeps the rest; ``"doubled"`` puts the whole mixed batch before the whole
        original batch (2B samples, originals from B on)."""
        partial = batch["partial"]
        inp, pseudo = self.resample(partial, self.generator) if resample else (partial, partial)
        image = batch.get("image")
        doubled = self.config.weak_batch == "doubled"
        h = partial.shape[0] if doubled else partial.shape[0] // 2
        if h == 0:
            return inp, pseudo, image, 0
        first = batch if doubled else _slice_batch(batch, slice(0, h))
        mixed = self.mixup(dict(first, partial=inp[:h], gt=pseudo[:h]), self.generator)
        rest = slice(0, None) if doubled else slice(h, None)
        inp = torch.cat([mixed["partial"], inp[rest]])
        pseudo = torch.cat([mixed["gt"], pseudo[rest]])
        if image is not None:
            image = torch.cat([mixed["image"], image[rest]])
        return inp, pseudo, image, h

    def point_cloud(self, batch: Batch) -> Terms:
        """L_PC: weighted Chamfer to the pseudo-GT with resampling and mixup: on the whole batch
        mixed (``weak_batch="half"``) or on [mixed batch; original batch] ("doubled")."""
        cfg = self.config
        if cfg.weak_batch == "doubled":
            inp, pseudo, image, _ = self.weak_inputs(batch)
        else:
            inp, pseudo = self.resample(batch["partial"], self.generator)
            mixed = self.mixup(dict(batch, partial=inp, gt=pseudo), self.generator)
            inp, pseudo, image = mixed["partial"], mixed["gt"], mixed.get("image")
        pred = self.predict(inp, image)
        loss = weighted_chamfer(pred, self.to_device(pseudo), cfg.beta, cfg.wcd_squared)
        return loss, {"wcd": loss.detach()}

    def image(self, batch: Batch) -> Terms:
        """L_I: DCD on the whole step's batch plus lambda * the rendering loss of the original
        samples' predictions against their own silhouettes and cameras (see weak_inputs)."""
        cfg = self.config
        inp, pseudo, image, h = self.weak_inputs(batch, cfg.resample_in_image_step)
        pred = self.predict(inp, image)
        if cfg.image_distance == "wcd":
            dcd = weighted_chamfer(pred, self.to_device(pseudo), cfg.beta, cfg.wcd_squared)
        else:
            dcd = density_aware_chamfer(pred, self.to_device(pseudo), cfg.dcd_alpha, cfg.dcd_squared,
                                        cfg.dcd_count_power, cfg.dcd_target_weight, cfg.dcd_size_factor,
                                        cfg.dcd_count_eps)
        originals = slice(0, None) if cfg.weak_batch == "doubled" else slice(h, None)
        sil = self.to_device(batch["silhouette"][originals])
        K, R, t = (self.to_device(batch[k][originals]) for k in ("K", "R", "t"))
        size = tuple(sil.shape[-2:])
        if cfg.render_size is not None and size != (cfg.render_size, cfg.render_size):
            new = (cfg.render_size, cfg.render_size)
            sil_4d = sil if sil.dim() == 4 else sil.unsqueeze(1)
            sil = (F.interpolate(sil_4d.float(), size=new, mode="area") >= 0.5).float()
            K, size = scale_intrinsics(K, new[1] / size[1], new[0] / size[0]), new
        rendered = render_silhouette(pred[h:], K, R, t, size, cfg.render_radius, profile=cfg.render_profile,
                                     points_per_pixel=cfg.render_points_per_pixel, value=cfg.render_value)
        if cfg.render_error == "mse":
            render = rendering_loss_mse(rendered, sil, cfg.render_eps, cfg.render_log_threshold)
        else:
            render = rendering_loss(rendered, sil, cfg.render_eps, cfg.log_sigma, cfg.edge_band)
        loss = dcd + cfg.render_lambda * render
        return loss, {("dcd" if cfg.image_distance == "dcd" else "image_wcd"): dcd.detach(), "render": render.detach()}
