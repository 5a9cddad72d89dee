"""Pictures every stage draws: clouds seen through a camera, captioned tiles, sheets."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .cameras import CameraSampling, make_view, project
from .images import composite

CELL = 160
BG = 235  # light grey: tiles stay readable over black renders


def draw_points(points_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                radius: int = 1, colors: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 picture of (N, 3) camera-frame points, near points drawn over far ones,
    coloured by depth, or with (N, 3) uint8 RGB ``colors`` shaded by depth (far points darker)."""
    uv, z = project(points_cam, K, np.eye(3), np.zeros(3))
    img = np.full((height, width, 3), BG, np.uint8)
    if len(z) == 0:
        return img
    zn = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
    if colors is None:
        colors = cv2.applyColorMap(np.round(255 * (1 - zn)).astype(np.uint8)[:, None],
                                   cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    else:
        colors = np.round(np.asarray(colors, np.float64) * (1 - 0.45 * zn[:, None])).astype(np.uint8)
    order = np.argsort(-z)  # far first, near painted last
    cols = np.round(uv[order, 0]).astype(int)
    rows = np.round(uv[order, 1]).astype(int)
    for dr in range(-radius + 1, radius + 1):
        for dc in range(-radius + 1, radius + 1):
            r, c = rows + dr, cols + dc
            ok = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            img[r[ok], c[ok]] = colors[order][ok]
    return img


def labelled_cell(img: np.ndarray, label: str = "", size: int = CELL) -> np.ndarray:
    """(size, size, 3) uint8 tile of an RGB or grey image with a caption on a light strip
    (readable over black renders too)."""
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    img = cv2.resize(np.ascontiguousarray(img), (size, size), interpolation=cv2.INTER_AREA)
    if label:
        cv2.rectangle(img, (0, 0), (size - 1, 18), (BG, BG, BG), -1)
        cv2.putText(img, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1,
                    cv2.LINE_AA)
    return img


def first_per_category(batches, count: int) -> list[dict]:
    """Up to ``count`` pairs for a figure, the first pair of each category in turn, from batches
    (dicts of per-pair lists or tensors with a "category" entry); each pair a dict of its entries."""
    picked, seen = [], set()
    for batch in batches:
        for i, cat in enumerate(batch["category"]):
            if cat not in seen:
                seen.add(cat)
                picked.append({k: v[i] for k, v in batch.items()})
        if len(picked) >= count:
            break
    return picked[:count]


def write_sheet(path, image: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB picture as PNG, making its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image[..., ::-1]):
        raise OSError(f"{path}: could not write PNG")


def stack_rows(rows: list[np.ndarray], fill: int = 255) -> np.ndarray:
    """(H_i, W_i, 3) uint8 pictures stacked top to bottom, right-padded with ``fill`` to the
    widest."""
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)),
                                  constant_values=fill) for r in rows], axis=0)


def to_rgb(img: np.ndarray) -> np.ndarray:
    """An image as cv2 reads it (H, W) grey or (H, W, 3 | 4) BGR(A), uint8 or wider, as (H, W, 3)
    uint8 RGB composited on black: what the loaders give the network."""
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.dtype != np.uint8:
        img = (img / np.iinfo(img.dtype).max * 255).round().astype(np.uint8)
    order = [2, 1, 0, 3][:img.shape[2]]  # BGR(A) -> RGB(A) planes
    return np.ascontiguousarray(np.moveaxis(composite(np.moveaxis(img[..., order], -1, 0),
                                                      "black"), 0, -1))


KEPT, ADDED, TRUTH = (70, 110, 170), (235, 120, 20), (60, 150, 80)  # RGB of the picture's points


def nearest_distances(a: np.ndarray, b: np.ndarray, chunk: int = 1024,
                      exclude_self: bool = False) -> np.ndarray:
    """(N,) float distance from each of the (N, 3) points ``a`` to its nearest of the (M, 3)
    points ``b`` (exact; in chunks of ``chunk`` rows to bound memory). ``exclude_self``: ``b``
    is ``a``, and a point's own index does not count (its nearest other point)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    out = np.empty(len(a))
    for i in range(0, len(a), chunk):
        d2 = ((a[i:i + chunk, None, :] - b[None, :, :]) ** 2).sum(-1)
        if exclude_self:
            rows = np.arange(len(d2))
            d2[rows, i + rows] = np.inf
        out[i:i + chunk] = np.sqrt(d2.min(axis=1))
    return out


def added_points(partial: np.ndarray, completed: np.ndarray) -> np.ndarray:
    """(M,) bool: the points of the (M, 3) ``completed`` cloud that are not on the (N, 3)
    ``partial``: farther from it than twice the partial's median point spacing."""
    spacing = float(np.median(nearest_distances(partial, partial, exclude_self=True))) \
        if len(partial) > 1 else 0.0
    return nearest_distances(completed, partial) > 2 * spacing


def comparison_picture(partial: np.ndarray, completed: np.ndarray, gt: np.ndarray | None = None,
                       size: int = 240, azimuths: tuple[float, ...] = (45.0, 165.0, 285.0)
                       ) -> np.ndarray:
    """(len(azimuths) size, 2 or 3 size, 3) uint8 RGB, one row per view (azimuth in degrees,
    25 degrees up): the (N, 3) partial, the (M, 3) completion with the points the network added
    (:func:`added_points`) in orange over the kept ones in blue, and the (K, 3) ground truth in
    green when it is known. All in the partial's frame, captioned with their point counts."""
    added = added_points(partial, completed)
    clouds = [("partial", np.asarray(partial), np.tile(KEPT, (len(partial), 1))),
              (f"completion: {int(added.sum())} added", np.asarray(completed),
               np.where(added[:, None], ADDED, KEPT))]
    if gt is not None:
        clouds.append(("ground truth", np.asarray(gt), np.tile(TRUTH, (len(gt), 1))))
    rows = []
    for azimuth in azimuths:
        view = make_view(azimuth, 25.0, 0.8, CameraSampling(), size, size)
        panels = []
        for name, pts, colors in clouds:
            cam = np.asarray(pts, np.float64) @ view.R.T + view.t
            img = draw_points(cam, view.K, size, size, radius=2, colors=colors)
            cv2.putText(img, f"{name} ({len(pts)})", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (20, 20, 20), 1, cv2.LINE_AA)
            panels.append(img)
        rows.append(np.concatenate(panels, axis=1))
    return np.concatenate(rows, axis=0)
