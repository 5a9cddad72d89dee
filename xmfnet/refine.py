"""Inference-time refinement of a completion toward the partial's surface (post-processing, not
the network; off by default).

A completion point that lies within ``snap`` (Euclidean, the clouds' units) of its nearest
partial point is moved onto the partial's local surface; points farther away (the hidden side
the network filled in) stay where they are, and the completion keeps its point count. Where the
surface is, around a point, is read from its k nearest partial points in one of three ways
(:data:`METHODS`):

- ``nearest``: the nearest partial point itself;
- ``mean``: the mean of the k nearest;
- ``plane``: the orthogonal projection onto the plane fitted to the k nearest (through their
  mean, normal to their least direction of spread), which keeps the point's position along the
  surface and so the coverage the network gave it.

The partial is taken as lying on the object's surface (a sensor's noise moves the snapped points
with it). ``docs/RESULTS.md`` ("Snapping the decoded points onto the partial") measures them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import knob

METHODS = ("plane", "mean", "nearest")
# Completion points whose neighbours are found at once: a (B, CHUNK, N) distance matrix.
CHUNK = 1024


@dataclass(frozen=True)
class RefineSpec:
    """The refinement ``xmfnet eval`` and ``xmfnet complete`` apply when ``snap`` > 0."""

    snap: float = knob(0.0, "Refine the completion (post-processing, not the network): move each "
                       "point within this distance of the partial onto the partial's local surface "
                       "(normalised units; the F-score's radius is 0.0316). 0: off, the network's "
                       "output as it is.")
    method: str = knob("plane", "How the refinement finds the surface from the k nearest partial "
                       "points: plane (project onto their fitted plane), mean (their mean) or "
                       "nearest (the nearest point).", METHODS)
    neighbours: int = knob(8, "k, the partial points the refinement's plane or mean is made of.")

    def __post_init__(self) -> None:
        if not self.snap >= 0:
            raise ValueError(f"the refinement's snap distance must be >= 0, got {self.snap}")
        if self.method not in METHODS:
            raise ValueError(f"the refinement's method must be one of {METHODS}, got {self.method!r}")
        if self.neighbours < (3 if self.method == "plane" else 1):
            raise ValueError(f"the refinement's {self.method} needs at least "
                             f"{3 if self.method == 'plane' else 1} neighbours, got {self.neighbours}")

    def apply(self, partial: torch.Tensor, completion: torch.Tensor) -> torch.Tensor:
        """:func:`refine_to_partial` with these settings; ``completion`` itself when off."""
        if self.snap == 0:
            return completion
        return refine_to_partial(partial, completion, self.snap, self.method, self.neighbours)


def _surface_points(x: torch.Tensor, neighbours: torch.Tensor, method: str) -> torch.Tensor:
    """Where ``method`` puts each point on the surface its neighbours describe.

    Args:
        x: (B, m, 3) float points; neighbours: (B, m, k, 3) float, nearest first.
    Returns:
        (B, m, 3) float.
    """
    if method == "nearest":
        return neighbours[:, :, 0]
    centre = neighbours.mean(2)
    if method == "mean":
        return centre
    spread = neighbours - centre.unsqueeze(2)
    # eigh sorts eigenvalues ascending: column 0 is the direction of least spread, the normal.
    normal = torch.linalg.eigh(spread.transpose(-1, -2) @ spread)[1][..., 0]
    return x - ((x - centre) * normal).sum(-1, keepdim=True) * normal


def refine_to_partial(partial: torch.Tensor, completion: torch.Tensor, snap: float,
                      method: str = "plane", neighbours: int = 8) -> torch.Tensor:
    """Move the completion's points near the partial onto the partial's local surface.

    Args:
        partial: (B, N, 3) float, the network's input partial (the surface that was seen).
        completion: (B, M, 3) float, in the partial's frame.
        snap: a point whose nearest partial point is nearer than this (Euclidean) is moved;
            the others are returned as they are.
        method: one of :data:`METHODS` (see the module's docstring).
        neighbours: k partial points for ``mean`` and ``plane`` (at most N is used).

    Returns:
        (B, M, 3) float, the completion's dtype: moved points where near, the rest unchanged.
    """
    if partial.dim() != 3 or partial.shape[-1] != 3 or completion.dim() != 3 or completion.shape[-1] != 3:
        raise ValueError(f"expected (B, N, 3) partial and (B, M, 3) completion clouds, got "
                         f"{tuple(partial.shape)} and {tuple(completion.shape)}")
    if partial.shape[0] != completion.shape[0] or partial.shape[1] == 0:
        raise ValueError(f"the partial {tuple(partial.shape)} must be non-empty and match the "
                         f"completion's batch {tuple(completion.shape)}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    k = 1 if method == "nearest" else min(neighbours, partial.shape[1])
    p, out = partial.float(), completion.float().clone()
    batch = torch.arange(p.shape[0], device=p.device)[:, None, None]
    for start in range(0, completion.shape[1], CHUNK):
        x = out[:, start:start + CHUNK]
        dist, idx = torch.cdist(x, p, compute_mode="donot_use_mm_for_euclid_dist").topk(k, dim=-1, largest=False, sorted=True)
        moved = _surface_points(x, p[batch, idx], method)
        out[:, start:start + CHUNK] = torch.where(dist[..., :1] < snap, moved, x)
    return out.to(completion.dtype)
