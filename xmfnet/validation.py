"""Validation during training: the network scored on held-out pairs at an epoch's end, with the
protocol of :func:`xmfnet.evaluate.evaluate_model`, over every rank's share."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import torch

from .distributed import DistContext, broadcast_buffers, gather_lists
from .evaluate import EvalReport, evaluate_model


def validate(model: torch.nn.Module, data: Iterable[dict[str, Any]], ctx: DistContext,
             device: torch.device) -> dict[str, Any]:
    """``val_cd``, ``val_fscore`` (the means over categories) and ``val_pairs`` of ``model`` on
    the batches ``data`` (the training batch contract).

    Every rank scores its share of the validation data (a ``once`` stream gives each pair to
    exactly one rank) with rank 0's BatchNorm statistics, so the result is that of the checkpoint
    saved next; the per-pair results are gathered and summarised together (collective under DDP).
    """
    broadcast_buffers(model, ctx)  # every rank evaluates rank 0's (saved) model
    # The baseline is the same every epoch, and the curves do not show it.
    report = evaluate_model(model, data, device=device, baseline=False)
    samples = gather_lists(report.samples, ctx)
    mean = EvalReport(samples, report.threshold).summary()["mean"]
    return {"val_cd": mean["cd"], "val_fscore": mean["fscore"], "val_pairs": len(samples)}
