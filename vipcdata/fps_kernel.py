"""The compiled loop of farthest point sampling (numba), behind
:func:`vipcdata.geometry.farthest_point_indices` and, for CPU tensors, :func:`xmfnet.ops.sample_farthest_points`.

The greedy choice is sequential in the picks: as array operations each pick is a few passes over
the (B, N) distances, each a separate call; here a batch is one call, and each pass over the N
points runs along one contiguous coordinate row, which the compiler vectorises. Its naive
reference, one pick at a time in float64, is ``naive_farthest_point_indices`` in
``tests/vipcdata/_reference.py``.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def farthest_points(coords, start, nearest, out):
    """Greedy farthest point sampling of each cloud, written to ``out``.

    Args:
        coords: (B, D, N) float32 C-contiguous, the clouds' coordinates one row per axis
            (``points.transpose(0, 2, 1)`` of (B, N, D) clouds).
        start: (B,) int64 first pick of each cloud, in [0, N).
        nearest: (B, N) float32, set by the caller to ``inf`` for the points that may be picked
            and to -1 for those that may not; overwritten with each point's squared distance to
            its nearest pick (-1 stays: a distance is never below it).
        out: (B, K) int64, written with the picks in selection order.

    Squared distances are summed over the axes in order and the next pick is the first index of
    the largest, as ``(diff * diff).sum(-1)`` and ``argmax`` in float32 would pick. Once the
    largest is 0 or less (every point that may be picked is, or coincides with, a pick) the same
    index would be picked forever: it fills the rest of the row.
    """
    B, D, N = coords.shape
    K = out.shape[1]
    d = np.empty(N, np.float32)
    for b in range(B):
        p = coords[b]
        near = nearest[b]
        cur = start[b]
        for i in range(K):
            out[b, i] = cur
            centre = p[0, cur]
            for j in range(N):
                diff = p[0, j] - centre
                d[j] = diff * diff
            for c in range(1, D):
                centre = p[c, cur]
                for j in range(N):
                    diff = p[c, j] - centre
                    d[j] += diff * diff
            best = np.float32(-1.0)
            for j in range(N):
                v = min(near[j], d[j])
                near[j] = v
                best = max(best, v)
            cur = 0
            for j in range(N):  # the first index of the largest, as argmax
                if near[j] == best:
                    cur = j
                    break
            if best <= 0:
                out[b, i + 1:] = cur
                break
