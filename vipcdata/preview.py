"""Contact sheets: renders, silhouettes, depth, partials and the complete cloud of an object."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from . import layout
from .cameras import GL_TO_CV, View, project
from .generate import decode_depth

CELL = 160
BG = 235


def draw_points(points_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                radius: int = 1) -> np.ndarray:
    """(H, W, 3) uint8 picture of (N, 3) camera-frame points, near points drawn over far ones,
    coloured by depth."""
    uv, z = project(points_cam, K, np.eye(3), np.zeros(3))
    img = np.full((height, width, 3), BG, np.uint8)
    if len(z) == 0:
        return img
    zn = (z - z.min()) / max(float(np.ptp(z)), 1e-9)
    colors = cv2.applyColorMap(np.round(255 * (1 - zn)).astype(np.uint8)[:, None],
                               cv2.COLORMAP_VIRIDIS)[:, 0, ::-1]
    order = np.argsort(-z)  # far first, near painted last
    cols = np.round(uv[order, 0]).astype(int)
    rows = np.round(uv[order, 1]).astype(int)
    for dr in range(-radius + 1, radius + 1):
        for dc in range(-radius + 1, radius + 1):
            r, c = rows + dr, cols + dc
            ok = (r >= 0) & (r < height) & (c >= 0) & (c < width)
            img[r[ok], c[ok]] = colors[order][ok]
    return img


def _view_camera_points(points_view: np.ndarray, view: View) -> np.ndarray:
    """View-frame points (the `.dat` frame) -> OpenCV camera frame of the same view."""
    return points_view @ GL_TO_CV.T + np.array([0.0, 0.0, view.distance])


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


def _read_png(path: Path, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ValueError(f"{path}: missing or unreadable image")
    return img


def contact_sheet(root, key: layout.ObjectKey, max_views: int = 6) -> np.ndarray:
    """(H, W, 3) uint8 sheet: one column per view; rows = render, silhouette, depth, partial,
    complete cloud (both drawn with that view's camera)."""
    root = Path(root)
    meta = json.loads((key.dir(root, layout.VIEW_DIR) / layout.EXTRA_FILES["cameras"])
                      .read_text())
    views = [View.from_json(v) for v in meta["views"]]
    chosen = np.linspace(0, len(views) - 1, min(max_views, len(views))).round().astype(int)
    columns = []
    for v in chosen:
        view, rec, name = views[v], meta["views"][v], layout.view_name(int(v))
        vdir = key.dir(root, layout.VIEW_DIR)
        rgba = _read_png(vdir / "rendering" / f"{name}.png")
        if rgba.ndim == 3 and rgba.shape[2] == 4:
            a = rgba[..., 3:].astype(np.float32) / 255
            rgb = (rgba[..., 2::-1] * a + BG * (1 - a)).astype(np.uint8)
        else:
            rgb = rgba[..., ::-1]
        sil = _read_png(vdir / "silhouette" / f"{name}.png")
        depth = decode_depth(_read_png(vdir / "depth" / f"{name}.png"), rec["depth_near"],
                             rec["depth_far"])
        hit = depth > 0
        dn = np.zeros(depth.shape, np.uint8)
        if hit.any():
            d = depth[hit]
            dn[hit] = np.round(255 * (1 - (d - d.min()) / max(float(np.ptp(d)), 1e-9)))
        dimg = cv2.applyColorMap(dn, cv2.COLORMAP_VIRIDIS)[..., ::-1].copy()
        dimg[~hit] = BG
        size = (view.width, view.height)
        partial = layout.read_dat(layout.partial_path(root, key, int(v)))
        gt = layout.read_dat(layout.gt_path(root, key, int(v)))
        columns.append(np.concatenate([
            labelled_cell(rgb, f"view {name}"), labelled_cell(sil, "silhouette"),
            labelled_cell(dimg, "depth"),
            labelled_cell(draw_points(_view_camera_points(partial, view), view.K, *size),
                  f"partial {rec['distinct_points']}"),
            labelled_cell(draw_points(_view_camera_points(gt, view), view.K, *size),
                  f"complete {len(gt)}"),
        ], axis=0))
    sheet = np.concatenate(columns, axis=1)
    title = np.full((22, sheet.shape[1], 3), 255, np.uint8)
    cv2.putText(title, f"{meta['category']} {key.synset}/{key.model}", (4, 16),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([title, sheet], axis=0)


def write_sheet(path, image: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image[..., ::-1]):
        raise OSError(f"{path}: could not write PNG")


def dataset_sheet(root, keys: list[layout.ObjectKey], views: int = 4) -> np.ndarray:
    """Several objects' sheets stacked vertically (same width)."""
    sheets = [contact_sheet(root, k, views) for k in keys]
    width = max(s.shape[1] for s in sheets)
    padded = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=255)
              for s in sheets]
    return np.concatenate(padded, axis=0)
