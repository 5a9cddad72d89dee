"""Contact sheets of a generated tree: renders, silhouettes, depth, partials and the complete cloud of an object."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .. import layout
from ..cameras import GL_TO_CV, View
from ..drawing import BG, draw_points, labelled_cell, stack_rows
from ..images import composite, decode_depth


def _view_camera_points(points_view: np.ndarray, view: View) -> np.ndarray:
    """View-frame points (the `.dat` frame) -> OpenCV camera frame of the same view."""
    return points_view @ GL_TO_CV.T + np.array([0.0, 0.0, view.distance])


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
        planes = np.moveaxis(cv2.cvtColor(rgba, cv2.COLOR_BGRA2RGBA if rgba.shape[2] == 4
                                          else cv2.COLOR_BGR2RGB), -1, 0)
        rgb = np.moveaxis(composite(planes, BG), 0, -1)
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


def dataset_sheet(root, keys: list[layout.ObjectKey], views: int = 4) -> np.ndarray:
    """Several objects' sheets stacked vertically (same width)."""
    return stack_rows([contact_sheet(root, k, views) for k in keys])
