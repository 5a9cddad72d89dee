"""Where the packages meet: generated cameras drive the differentiable renderer."""

import json

import cv2
import numpy as np
import torch

from vipcdata import layout
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from xmfnet.render import render_silhouette


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def _render_views(root):
    """Yield (family, soft silhouette of the view's GT, stored silhouette) for every view."""
    for key in layout.complete_objects(root):
        vdir = key.dir(root, layout.VIEW_DIR)
        meta = json.loads((vdir / "cameras.json").read_text())
        for v, rec in enumerate(meta["views"]):
            gt = layout.read_dat(layout.gt_path(root, key, v))
            # The .dat frame is the view frame; the camera there is diag(1,-1,-1), (0, 0, d).
            R = torch.diag(torch.tensor([1.0, -1.0, -1.0]))[None]
            t = torch.tensor([[0.0, 0.0, rec["distance"]]])
            K = torch.tensor(rec["K"], dtype=torch.float32)[None]
            soft = render_silhouette(torch.from_numpy(gt)[None], K, R, t, (224, 224))[0]
            sil = cv2.imread(str(vdir / "silhouette" / f"{v:02d}.png"), cv2.IMREAD_UNCHANGED) > 0
            yield meta["category"], soft.numpy() >= 0.5, sil


def test_rendered_gt_cloud_overlaps_the_generated_silhouette(tmp_path):
    """The GT of a view, splatted with that view's camera, lands on the view's silhouette.

    Splats of radius 0.025 (2.8 px) from a dense GT (8192 points: 2048 leave holes on objects
    close to the camera) cover compact shapes (sofa, car, cabinet) almost exactly; they widen
    thin parts (chair legs, wings) by up to the radius, so for those only the splats' staying
    within the silhouette grown by the radius is asserted.
    """
    tasks = procedural_tasks([(c, 2) for c in ("sofa", "car", "cabinet", "chair", "airplane")],
                             seed=0)
    cfg = GenerateConfig(views=2, complete_points=8192)
    generate(tasks, tmp_path, cfg, progress=False, log=lambda m: None)
    grow = np.ones((7, 7), np.uint8)
    for family, splats, sil in _render_views(tmp_path):
        if family in ("sofa", "car", "cabinet"):
            assert _iou(splats, sil) >= 0.9, family
        grown = cv2.dilate(sil.astype(np.uint8), grow) > 0
        assert (splats & grown).sum() / splats.sum() >= 0.97, family
        assert (splats & sil).sum() / sil.sum() >= 0.85, family
