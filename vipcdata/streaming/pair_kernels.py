"""Compiled per-pair pixel work of the realism pair path (numba): one pass that composites a
stored crop, lights it and lays it over a background, the thresholded silhouette, and the
bounding box of packed silhouette rows.

One pass over the crop instead of OpenCV calls: those are several passes (compositing,
lighting) with a float field made per pair, then a masked add per channel over the whole image
(docs/BENCHMARKS.md). The loops are written so that LLVM vectorises them: no branch inside a
row, integers for the compositing, float32 for the light.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, fastmath=True, boundscheck=False)
def compose_crop(planes, alpha, out, y0, x0, sil, gains, row_slope, column_slope, coords):
    """Composite ``planes`` on black, light them and lay them over ``out``, in place.

    For each pixel (y, x) of ``out`` the crop covers, and channel c: ``v = round(planes[c]
    alpha / 255)`` (the compositing of :func:`vipcdata.images.composite`, exact), ``lit =
    round(v field gains[c])`` clipped to [0, 255] with ``field = 1 + row_slope coords[y] +
    column_slope coords[x]`` (the light of :class:`vipcdata.streaming.realism.Lighting`; halves
    round up), then ``out = lit`` inside the silhouette and ``min(lit + out, 255)`` outside it
    (``out`` holds the background there).

    Args:
        planes: (C >= 3, h, w) uint8 colour planes (the first three are used).
        alpha: (h, w) uint8 straight alpha (255 for opaque RGB).
        out: (3, S, S) uint8, the crop's pixels at rows y0.., columns x0.. (the rest untouched).
        sil: (S, S) uint8 {0, 1}.
        gains: (3,) float32; row_slope, column_slope: float32 (no light: 1, 0, 0).
        coords: (S,) float32 pixel centres from -1 to 1.
    """
    h, w = alpha.shape
    columns = column_slope * coords[x0:x0 + w]
    for y in range(h):
        a_row, s_row = alpha[y], sil[y0 + y, x0:x0 + w]
        r = np.float32(1.0) + row_slope * coords[y0 + y]
        for c in range(3):
            g = gains[c]
            src, dst = planes[c, y], out[c, y0 + y, x0:x0 + w]
            for x in range(w):
                v = np.int32(src[x]) * np.int32(a_row[x]) + 127
                v = (v + 1 + (v >> 8)) >> 8  # v // 255, exact for v < 65536
                f = np.float32(v) * (r + columns[x]) * g + np.float32(0.5)
                lit = np.int32(min(max(f, np.float32(0.0)), np.float32(255.0)))
                dst[x] = min(lit + np.int32(dst[x]) * (1 - np.int32(s_row[x])), 255)


@numba.njit(cache=True, boundscheck=False)
def brightest_at_least(image, level):
    """(3, S, S) uint8 -> new (S, S) uint8 {0, 1}: 1 where some channel is >= ``level``."""
    if level <= 0:
        return np.ones(image.shape[1:], np.uint8)
    out = np.empty(image.shape[1:], np.uint8)
    below = np.uint8(level - 1)
    for y in range(image.shape[1]):
        r, g, b, o = image[0, y], image[1, y], image[2, y], out[y]
        for x in range(image.shape[2]):  # uint8 throughout, so that it vectorises
            o[x] = np.uint8(max(max(r[x], g[x]), b[x]) > below)
    return out


@numba.njit(cache=True, boundscheck=False)
def packed_box(bits, width):
    """Bounding box of a silhouette given as ``np.packbits`` rows: ``bits`` (S, ceil(width /
    8)) uint8 -> (x, y, w, h) as ``cv2.boundingRect`` of the unpacked mask ((0, 0, 0, 0) when
    empty), on rows 8x smaller than the mask's."""
    rows, nb = bits.shape
    columns = np.zeros(nb, np.uint8)  # OR of every row
    y_first, y_last = -1, -1
    for y in range(rows):
        seen = np.uint8(0)
        for j in range(nb):
            columns[j] |= bits[y, j]
            seen |= bits[y, j]
        if seen:
            if y_first < 0:
                y_first = y
            y_last = y
    if y_first < 0:
        return 0, 0, 0, 0
    x_first, x_last = -1, -1
    for x in range(width):  # bit 7 of byte 0 is column 0
        if columns[x >> 3] & (0x80 >> (x & 7)):
            if x_first < 0:
                x_first = x
            x_last = x
    return x_first, y_first, x_last - x_first + 1, y_last - y_first + 1
