"""The occluder's shape, compiled (numba): the size at which an ellipse or
rectangle centred on a silhouette pixel covers a drawn share of the silhouette, and its mask.

The size is an exact quantile of the silhouette pixels' distances to the centre in the shape's
metric (the reaches by one compiled scan of the silhouette's box, the quantile by numpy's
``np.partition``): in whole-array numpy it is many array calls per pair, the largest cost of the
realism transforms (docs/BENCHMARKS.md). The loops run row by row without branches, so that
they vectorise. Float32 throughout, as the numpy form (the
tests hold the two equal).
"""

from __future__ import annotations

import math

import numba
import numpy as np


def occluder_shape(sil: np.ndarray, x0: int, y0: int, w: int, h: int, fraction: float,
                   centre: int, aspect: float, rect: bool, image: np.ndarray | None = None,
                   levels: np.ndarray | None = None):
    """The occluder over ``sil`` whose silhouette pixels lie in the box (x0, y0, w, h).

    Args:
        sil: (S, S) uint8, 1 inside the silhouette, else 0 (at least one pixel in the box).
        fraction: share of the silhouette to cover. centre: which silhouette pixel, in
            row-major order. aspect: x / y scale of the shape. rect: rectangle, else ellipse.
        image: optional (3, S, S) uint8, painted in place with ``levels`` (3,) uint8 inside the
            shape (the pair path: no mask-sized copies per channel).
    Returns:
        (row0, row1, col0, col1, mask (row1 - row0, col1 - col0) uint8 {0, 1}, covered share
        of the silhouette).
    """
    mx, my = np.float32(aspect), np.float32(1.0 / aspect)
    cx, cy, reach = _reaches(sil, x0, y0, w, h, centre, mx, my, rect)
    need = max(1, math.ceil(fraction * len(reach)))
    r = np.partition(reach, need - 1)[need - 1]  # numpy's introselect: ~8x numba's here
    r0, r1, c0, c1, mask, covered = _mask(sil, cx, cy, r, mx, my, rect, image, levels)
    return r0, r1, c0, c1, mask, covered / len(reach)


@numba.njit(cache=True, boundscheck=False)
def _reaches(sil, x0, y0, w, h, centre, mx, my, rect):
    """The ``centre``-th silhouette pixel of the box in row-major order (X, Y), and the reach
    of every silhouette pixel of the box from it, (area,) float32 in row-major order."""
    seen, cy = 0, y0 + h - 1
    for y in range(y0, y0 + h):  # its row, by counts per row
        row, count = sil[y, x0:x0 + w], np.int32(0)
        for x in range(w):
            count += np.int32(row[x])
        if seen + count > centre:
            cy = y
            break
        seen += count
    row, cx = sil[cy], x0
    for x in range(x0, x0 + w):
        if row[x]:
            if seen == centre:
                cx = x
                break
            seen += 1
    across = _across(x0, w, cx, mx, rect)
    line = np.empty(w, np.float32)
    reach = np.empty(w * h, np.float32)
    area = 0
    for y in range(y0, y0 + h):
        row = sil[y, x0:x0 + w]
        _line(across, np.float32(y - cy) * my, rect, line)
        for x in range(w):  # kept where the silhouette is: no branch
            reach[area] = line[x]
            area += np.int64(row[x])
    return cx, cy, reach[:area]


@numba.njit(cache=True)
def _across(x0, w, X, mx, rect):
    """(w,) float32: the column part of the reach from column X for columns x0.. (squared
    for the ellipse, absolute for the rectangle)."""
    out = np.empty(w, np.float32)
    for x in range(w):
        dx = np.float32(x0 + x - X) * mx
        out[x] = abs(dx) if rect else dx * dx
    return out


@numba.njit(cache=True)
def _line(across, dy, rect, out):
    """One row's reaches into ``out`` from ``across`` and the row's ``dy``: the size at which
    the shape reaches each pixel, ``max(|dx|, |dy|)`` (rectangle) or ``dx^2 + dy^2`` (ellipse,
    squared)."""
    if rect:
        ady = abs(dy)
        for x in range(len(out)):
            out[x] = max(across[x], ady)
    else:
        dy2 = dy * dy
        for x in range(len(out)):
            out[x] = across[x] + dy2


@numba.njit(cache=True, boundscheck=False)
def _mask(sil, X, Y, r, mx, my, rect, image, levels):
    """The shape of size ``r`` centred on pixel (X, Y): its row and column range, mask and the
    silhouette pixels it covers; ``image`` (or None) painted with ``levels`` inside it."""
    # It lies within r / scale pixels of its centre on each axis (+1: rounding).
    extent = np.float32(r if rect else math.sqrt(r))
    half_x = int(extent / mx + np.float32(1.0))
    half_y = int(extent / my + np.float32(1.0))
    size = sil.shape[0]
    c0, c1 = max(0, X - half_x), min(size, X + half_x + 1)
    r0, r1 = max(0, Y - half_y), min(size, Y + half_y + 1)
    w = c1 - c0
    mask = np.zeros((r1 - r0, w), np.uint8)
    across, line = _across(c0, w, X, mx, rect), np.empty(w, np.float32)
    covered = 0
    for y in range(r0, r1):  # row by row, without branches
        inside, row = mask[y - r0], sil[y, c0:c1]
        _line(across, np.float32(y - Y) * my, rect, line)
        for x in range(w):
            inside[x] = line[x] <= r
        for x in range(w):
            covered += np.int64(inside[x] & row[x])
        if image is not None:
            for c in range(3):
                level, dst = levels[c], image[c, y, c0:c1]
                for x in range(w):
                    dst[x] = level if inside[x] else dst[x]
    return r0, r1, c0, c1, mask, covered
