"""The compiled per-pixel loop of :func:`vipcdata.sensors.sensor_partial` (numba).

One pass over a view's covered pixels in a random order, measuring each until the partial has
its points: dropout first (grazing incidence, depth discontinuities), then for the pixels kept
flying pixels, axial noise, disparity quantisation, lateral jitter and the move to the output
frame. As numpy, the same steps are dozens of array calls per view whatever the point count;
here they are one call (docs/BENCHMARKS.md). The random numbers come from a SplitMix64 stream keyed
per view, so a view's partial depends only on (key, depth codes, camera, sensor), whichever
process computes it.

:meth:`vipcdata.sensors.SensorModel.apply` is the reference in numpy: every pixel measured,
the same closed forms; the tests compare their statistics.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)

# Layout of the per-view parameter vector (vipcdata.sensors.kernel_params).
(STEP, OFFSET, GRAZE_LO, GRAZE_HI, GRAZE_INV_COS2, JUMP, EDGE_DROPOUT, FLY_FRACTION, FLY_EXTENT,
 AXIAL_C2, AXIAL_C1, AXIAL_C0, DISPARITY_LEVELS, LATERAL_PX, N_PARAMS) = range(15)


@numba.njit(cache=True)
def _next(state):
    """SplitMix64: the next 64-bit output of ``state`` (a (1,) uint64 array, advanced)."""
    s = state[0] + _GOLDEN
    state[0] = s
    s = (s ^ (s >> np.uint64(30))) * _MIX1
    s = (s ^ (s >> np.uint64(27))) * _MIX2
    return s ^ (s >> np.uint64(31))


@numba.njit(cache=True)
def _uniform(state):
    """A float64 uniform on [0, 1) (53 random bits)."""
    return np.float64(_next(state) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def _below(state, m):
    """An integer uniform on [0, m), m < 2**32 (Lemire's multiply-shift; bias < m / 2**32)."""
    return np.int64(((_next(state) >> np.uint64(32)) * np.uint64(m)) >> np.uint64(32))


@numba.njit(cache=True)
def _normal_pair(state):
    """Two independent standard normals (Marsaglia's polar method: no trigonometry)."""
    while True:
        x = 2.0 * _uniform(state) - 1.0
        y = 2.0 * _uniform(state) - 1.0
        s = x * x + y * y
        if 0.0 < s < 1.0:
            f = math.sqrt(-2.0 * math.log(s) / s)
            return x * f, y * f


@numba.njit(cache=True)
def measure_view(code, y0, x0, count, key, p, K, R, t, out):
    """Fill ``out`` with ``count`` measured points of one view; returns how many are distinct
    (the rest repeat random ones), 0 when nothing was measured, -1 when ``code`` is empty.

    Args:
        code: (h, w) uint16 C-contiguous depth codes (0 = background) of a box holding every
            covered pixel of the view, at (y0, x0) in the view's image.
        count: points wanted. key: uint64 seed of the view's random stream.
        p: (N_PARAMS,) float64 sensor parameters for this view (``kernel_params``).
        K: (3, 3) float64 intrinsics at the map's size.
        R, t: (3, 3), (3,) float64 world -> camera; points are written in the world frame,
            R^T (x - t).
        out: (count, 3) float32, written.
    """
    h, w = code.shape
    flat = code.ravel()
    order = np.empty(h * w, np.int32)  # the n covered pixels in pixel order, shuffled as drawn
    n = 0
    for i in range(h * w):
        order[n] = i
        n += flat[i] > 0
    if n == 0:
        return -1
    state = np.empty(1, np.uint64)
    state[0] = key
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    off = p[OFFSET]
    lo, hi = p[GRAZE_LO], p[GRAZE_HI]
    jump, edge_dropout = p[JUMP], p[EDGE_DROPOUT]
    c2, c1, c0 = p[AXIAL_C2], p[AXIAL_C1], p[AXIAL_C0]
    axial = c2 != 0.0 or c1 != 0.0 or c0 != 0.0
    levels, lateral = p[DISPARITY_LEVELS], p[LATERAL_PX]
    spare, has_spare = 0.0, False
    have = 0
    for i in range(n):
        if have == count:
            break
        j = i + _below(state, n - i)  # Fisher-Yates, one step per pixel drawn
        q = order[j]
        order[j] = order[i]
        order[i] = q
        r = q // w
        c = q - r * w
        # Depths in steps of the codes (code + offset): dropout is scale-free.
        up = flat[q - w] if r > 0 else 0
        down = flat[q + w] if r < h - 1 else 0
        left = flat[q - 1] if c > 0 else 0
        right = flat[q + 1] if c < w - 1 else 0
        silhouette = up == 0 or down == 0 or left == 0 or right == 0
        z = flat[q] + off
        a = (c + x0 - cx) / fx
        b = (r + y0 - cy) / fy
        if lo < 90.0 and not silhouette:
            # 1 / cos^2 of the incidence from the central differences' normal
            # (-P, -Q, 1 + a P + b Q), as vipcdata.sensors.inv_cos2_incidence.
            zu, zd, zl, zr = up + off, down + off, left + off, right + off
            gq = (zd - zu) / (zd + zu) * fy
            gp = (zr - zl) / (zr + zl) * fx
            tt = 1.0 + a * gp + b * gq
            inv = (gp * gp + gq * gq + tt * tt) * (1.0 + a * a + b * b)
            if inv > p[GRAZE_INV_COS2]:
                angle = math.degrees(math.acos(math.sqrt(1.0 / inv)))
                if _uniform(state) * max(hi - lo, 1e-9) < angle - lo:
                    continue
        if edge_dropout > 0.0:
            edge = silhouette or abs(up + off - z) > jump or abs(down + off - z) > jump \
                or abs(left + off - z) > jump or abs(right + off - z) > jump
            if edge and _uniform(state) < edge_dropout:
                continue
        z *= p[STEP]  # object units from here on
        if silhouette and p[FLY_FRACTION] > 0.0:
            u = _uniform(state)
            extent = _uniform(state)
            if u < p[FLY_FRACTION]:
                z += extent * p[FLY_EXTENT]
        if axial:
            if has_spare:
                g = spare
                has_spare = False
            else:
                g, spare = _normal_pair(state)
                has_spare = True
            z += g * ((c2 * z + c1) * z + c0)
        if levels > 0.0:
            z = levels / max(math.floor(levels / max(z, 1e-9) + 0.5), 1.0)
        elif z <= 0.0:  # the noise pushed it through the camera
            continue
        if lateral > 0.0:
            ga, gb = _normal_pair(state)
            a += ga * (lateral / fx)
            b += gb * (lateral / fy)
        x, y, z = a * z - t[0], b * z - t[1], z - t[2]
        for k in range(3):
            out[have, k] = R[0, k] * x + R[1, k] * y + R[2, k] * z
        have += 1
    for i in range(have, count):
        if have == 0:
            break
        s = _below(state, have)
        for k in range(3):
            out[i, k] = out[s, k]
    return have
