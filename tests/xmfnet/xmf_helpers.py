"""Test helpers for the xmfnet tests: minimal weak-mode augmentations and a comparison
of metrics logs (synthetic batches: ``xmfnet.synthetic``).

These are NOT the project's augmentations (those live in vipcdata.augment); they only
honour the callable contracts the trainer expects.
"""

from __future__ import annotations

import math

import torch


def simple_resample(partial: torch.Tensor, generator: torch.Generator):
    """Drop the points nearest to a random direction (about a quarter), refill to N by
    repeating random survivors. Returns (input, pseudo_gt=partial)."""
    B, N, _ = partial.shape
    direction = torch.randn(B, 1, 3, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    score = (partial * direction).sum(-1)  # (B, N)
    keep = score.argsort(dim=1)[:, : (3 * N) // 4]
    refill = torch.randint(keep.shape[1], (B, N - keep.shape[1]), generator=generator)
    idx = torch.cat([keep, keep.gather(1, refill)], dim=1)
    return partial.gather(1, idx.unsqueeze(-1).expand(-1, -1, 3)), partial


def simple_mixup(batch: dict, generator: torch.Generator) -> dict:
    """Pair sample i with i+1 (cyclic); take a share lam ~ U[0.4, 0.6] of each cloud's
    points from i and the rest from i+1, blend images with the same lam."""
    out = dict(batch)
    B = batch["partial"].shape[0]
    if B < 2:
        return out
    lam = 0.4 + 0.2 * torch.rand((), generator=generator).item()
    other = torch.roll(torch.arange(B), -1)
    for key in ("partial", "gt"):
        pts = batch[key]
        n = pts.shape[1]
        k = int(round(lam * n))
        perm = torch.randperm(n, generator=generator)
        out[key] = torch.cat([pts[:, perm[:k]], pts[other][:, perm[k:]]], dim=1)
    if "image" in batch:
        out["image"] = lam * batch["image"] + (1 - lam) * batch["image"][other]
    return out


def assert_same_epoch_means(straight: list[dict], resumed: list[dict]) -> None:
    """The epoch records' loss means (not their times) equal an uninterrupted run's."""
    def means(recs):
        return {r["epoch"]: {k: v for k, v in r.items() if k not in ("epoch_time_s", "kind")}
                for r in recs if r["kind"] == "epoch"}
    a, b = means(straight), means(resumed)
    assert a.keys() == b.keys() and a
    for epoch in a:
        assert a[epoch].keys() == b[epoch].keys(), epoch
        for k, v in a[epoch].items():
            assert math.isclose(b[epoch][k], v, rel_tol=1e-9), (epoch, k, b[epoch][k], v)
