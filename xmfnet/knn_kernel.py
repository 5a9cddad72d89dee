"""The compiled K-smallest selection of :func:`xmfnet.ops.knn_indices` on CPU float32 (numba).

``torch.topk`` over each row of a distance block is the alternative; this kernel is faster on
CPU at the network's sizes (docs/BENCHMARKS.md) and orders exact ties by index, where
``torch.topk`` follows no set order (tested against a stable sort).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def smallest_k_indices(d, K, out):
    """The K smallest entries of each row of ``d``, by insertion into a sorted buffer: most
    entries lose one comparison to the current K-th, so a row costs about M comparisons.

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
