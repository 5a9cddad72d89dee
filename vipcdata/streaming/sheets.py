"""Contact sheet of training pairs as the loader makes them: a camera or frame error shows at
a glance."""

from __future__ import annotations

import numpy as np

from .. import layout
from ..drawing import draw_points, labelled_cell, stack_rows
from .collate import collate_pairs
from .pairs import PairConfig, expand


def pair_sheet(samples, views: int = 2) -> np.ndarray:
    """(H, W, 3) uint8 RGB: per sample and view, the image, its silhouette, and the GT and the
    partial drawn with the loader's camera (so a misaligned camera shows at a glance)."""
    rows = []
    cfg = PairConfig(policy="aligned", image_size=0)
    for s in samples:
        specs = {sp.p: sp for sp in expand(s, cfg, 0)}
        chosen = np.linspace(0, s.views - 1, min(views, s.views)).round().astype(int)
        cells = []
        for v in chosen:
            spec = specs.get(int(v)) or next(iter(specs.values()))
            b = {k: (x[0].numpy().astype(np.float64) if hasattr(x, "numpy") else x[0])
                 for k, x in collate_pairs([spec.make()], cfg).items()}
            size = b["image"].shape[-1]
            rgb = np.round(b["image"].transpose(1, 2, 0) * 255).astype(np.uint8)
            sil = (b["silhouette"][0] * 255).astype(np.uint8)
            cam = [b[k] @ b["R"].T + b["t"] for k in ("gt", "partial")]
            cells += [labelled_cell(rgb, f"{layout.CATEGORY_NAMES.get(s.synset, s.synset)} "
                                 f"v{spec.p:02d}"), labelled_cell(sil, "silhouette"),
                      labelled_cell(draw_points(cam[0], b["K"], size, size), "gt"),
                      labelled_cell(draw_points(cam[1], b["K"], size, size), "partial")]
        rows.append(np.concatenate(cells, axis=1))
    return stack_rows(rows)
