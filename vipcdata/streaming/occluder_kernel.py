"""The occluder's shape, compiled (numba): the size at which an ellipse or
rectangle centred on a silhouette pixel covers a drawn share of the silhouette, and its mask.

The size is an exact quantile of the silhouette pixels' distances to the centre in the shape's
metric (the pixels listed by ``cv2.findNonZero``, the quantile by numpy's ``np.partition``); as
whole-array numpy this took ~15 array calls, the largest cost of the realism transforms
(docs/BENCHMARKS.md). Float32 throughout, as the numpy form (the tests hold the two equal).
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np


@numba.njit(cache=True)
def _reach(dx, dy, rect):
    """The shape's size at which it reaches (dx, dy) (squared for the ellipse), float32."""
    if rect:
        return max(abs(dx), abs(dy))
    return dx * dx + dy * dy


def occluder_shape(sil: np.ndarray, x0: int, y0: int, w: int, h: int, fraction: float,
                   centre: int, aspect: float, rect: bool):
    """The occluder over ``sil`` whose silhouette pixels lie in the box (x0, y0, w, h).

    Args:
        sil: (S, S) uint8, nonzero inside the silhouette (at least one pixel).
        fraction: share of the silhouette to cover. centre: which silhouette pixel, in
            row-major order. aspect: x / y scale of the shape. rect: rectangle, else ellipse.
    Returns:
        (row0, row1, col0, col1, mask (row1 - row0, col1 - col0) uint8 {0, 1}, covered share
        of the silhouette).
    """
    mx, my = np.float32(aspect), np.float32(1.0 / aspect)
    # The pixels in row-major order by cv2 (one pass over the box: half the time of two
    # compiled scans), (area, 2) int32 (x, y); OpenCV 4 shapes it (area, 1, 2).
    pixels = cv2.findNonZero(sil[y0:y0 + h, x0:x0 + w]).reshape(-1, 2)
    cx, cy = int(pixels[centre, 0]), int(pixels[centre, 1])
    reach = _reaches(pixels, cx, cy, mx, my, rect)
    need = max(1, math.ceil(fraction * len(reach)))
    r = np.partition(reach, need - 1)[need - 1]  # numpy's introselect: ~8x numba's here
    r0, r1, c0, c1, mask, covered = _mask(sil, x0 + cx, y0 + cy, r, mx, my, rect)
    return r0, r1, c0, c1, mask, covered / len(reach)


@numba.njit(cache=True)
def _reaches(pixels, cx, cy, mx, my, rect):
    """(area,) float32 reach of each of ``pixels`` (area, 2) int32 (x, y) from (cx, cy)."""
    reach = np.empty(len(pixels), np.float32)
    for n in range(len(pixels)):
        reach[n] = _reach(np.float32(pixels[n, 0] - cx) * mx, np.float32(pixels[n, 1] - cy) * my,
                          rect)
    return reach


@numba.njit(cache=True)
def _mask(sil, X, Y, r, mx, my, rect):
    """The shape of size ``r`` centred on pixel (X, Y): its row and column range, mask and the
    silhouette pixels it covers."""
    # It lies within r / scale pixels of its centre on each axis (+1: rounding).
    extent = np.float32(r if rect else math.sqrt(r))
    half_x = int(extent / mx + np.float32(1.0))
    half_y = int(extent / my + np.float32(1.0))
    size = sil.shape[0]
    c0, c1 = max(0, X - half_x), min(size, X + half_x + 1)
    r0, r1 = max(0, Y - half_y), min(size, Y + half_y + 1)
    mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
    covered = 0
    for y in range(r0, r1):
        dy = np.float32(y - Y) * my
        for x in range(c0, c1):
            if _reach(np.float32(x - X) * mx, dy, rect) <= r:
                mask[y - r0, x - c0] = 1
                covered += sil[y, x] > 0
    return r0, r1, c0, c1, mask, covered
