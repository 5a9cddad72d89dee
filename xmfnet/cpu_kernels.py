"""Compiled CPU loops (numba) for ops whose PyTorch form is a long sequence of tiny kernels.

Farthest point sampling is sequential in the samples: in PyTorch each of its K steps is ~5
kernel launches over (B, N), ~0.1 ms of dispatch per step on CPU whatever the size, 58 ms per
forward pass of the small network (512 samples). Here it is one call. :mod:`xmfnet.ops` uses
these on CPU float32 tensors and PyTorch elsewhere: FPS gives the loop's indices exactly, the
selection orders exact ties by index where ``torch.topk`` follows no set order (tested).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def farthest_point_indices(points, K, start, out):
    """Greedy farthest point sampling of each cloud, written to ``out``.

    Args:
        points: (B, N, D) float32 C-contiguous.
        K: samples per cloud.
        start: (B,) int64 first index of each cloud.
        out: (B, K) int64, written in selection order.

    Squared distances are summed over D in order and the farthest is the first index of the
    maximum, as ``(diff * diff).sum(-1)`` and ``argmax`` in :func:`xmfnet.ops.sample_farthest_points`.
    """
    B, N, D = points.shape
    min_d = np.empty(N, np.float32)
    for b in range(B):
        p = points[b]
        min_d[:] = np.inf
        cur = start[b]
        for i in range(K):
            out[b, i] = cur
            best, best_j = np.float32(-1.0), 0
            for j in range(N):
                d = np.float32(0.0)
                for c in range(D):
                    diff = p[j, c] - p[cur, c]
                    d += diff * diff
                if d < min_d[j]:
                    min_d[j] = d
                if min_d[j] > best:
                    best, best_j = min_d[j], j
            cur = best_j


@numba.njit(cache=True)
def smallest_k_indices(d, K, out):
    """The K smallest entries of each row of ``d``, by insertion into a sorted buffer: most
    entries lose one comparison to the current K-th, so a row costs ~M comparisons (8192 rows
    of 512 at K=16: 15.6 ms, against 22.5 ms for ``torch.topk`` on 2 threads).

    Args:
        d: (R, M) float32 C-contiguous, M >= K.
        out: (R, K) int64, written: each row's indices by increasing value, ties by index.
    """
    R, M = d.shape
    vals = np.empty(K, np.float32)
    for r in range(R):
        row = d[r]
        o = out[r]
        n = 0
        for j in range(M):
            v = row[j]
            if n == K:
                if not v < vals[K - 1]:  # NaN never enters once the buffer is full
                    continue
                i = K - 1
            else:
                i = n
                n += 1
            while i > 0 and v < vals[i - 1]:  # strict: an equal earlier index stays ahead
                vals[i] = vals[i - 1]
                o[i] = o[i - 1]
                i -= 1
            vals[i] = v
            o[i] = j
