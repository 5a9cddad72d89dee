"""Picture of trained models at work: for a few test pairs, the input image, the partial, each
model's completion and the ground truth, seen from the image's own camera; one pair per category.

Usage: python tools/demo/figures.py --checkpoint CKPT [--checkpoint CKPT2 ...] --shards SHARDS_DIR
           [--split test] [--count 6] [--out completions.png]

CKPT: a checkpoint file or a bundled model's name (xmfnet/pretrained). Every model is given the
pair's whole stored partial (the column shown); a model with fewer input points reduces it by
farthest point sampling, as it does with any larger partial.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import cv2
import numpy as np
import torch

from vipcdata.drawing import draw_points, first_per_category, labelled_cell
from xmfnet.inference import load_model
from xmfnet.metrics import completion_metrics
from xmfnet.run import DataSpec, eval_loader

CELL = 192
# Pairs are drawn at the paper's image size whatever size a network reads (it resizes).
FIGURE_PX = 224


def _stacked(picked: list[dict]) -> dict:
    return {k: (torch.stack([p[k] for p in picked]) if torch.is_tensor(picked[0][k])
                else [p[k] for p in picked]) for k in picked[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, action="append")
    ap.add_argument("--shards", required=True, help="folder with <split>.json")
    ap.add_argument("--split", default="test")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--out", default="completions.png")
    args = ap.parse_args()

    # captions: a file by its run folder (RUN/checkpoints/last.pt), a bundled model by its name
    models = {Path(c).parent.parent.name if Path(c).is_file() else c.removeprefix("procedural-"): load_model(c)
              for c in args.checkpoint}
    widest = max((m.config for m in models.values()), key=lambda c: c.num_points)
    loader = eval_loader(DataSpec(shards=args.shards, split=args.split, workers=0),
                         dataclasses.replace(widest, image_size=FIGURE_PX), batch_size=args.count)
    batch = _stacked(first_per_category(loader, args.count))
    preds = {}
    with torch.no_grad():
        for name, model in models.items():
            pred = model(batch["partial"], None if model.config.unimodal else batch["image"])
            preds[name] = (pred, completion_metrics(pred, batch["gt"])["cd"])
    rows = []
    for i in range(len(batch["gt"])):
        K, R, t = (batch[k][i].double().numpy() for k in ("K", "R", "t"))
        rgb = np.round(batch["image"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        cells = [labelled_cell(rgb, f"image {batch['category'][i]}", CELL)]
        clouds = [(f"partial ({batch['partial'].shape[1]})", batch["partial"][i])]
        clouds += [(f"{name} CD {cd[i]:.2f}", pred[i]) for name, (pred, cd) in preds.items()]
        for text, pts in clouds + [("ground truth", batch["gt"][i])]:
            cam = pts.double().numpy() @ R.T + t
            cells.append(labelled_cell(draw_points(cam, K, FIGURE_PX, FIGURE_PX, radius=1), text, CELL))
        rows.append(np.concatenate(cells, axis=1))
    sheet = np.concatenate(rows, axis=0)
    cv2.imwrite(args.out, sheet[..., ::-1])
    print(f"wrote {args.out} ({len(rows)} pairs; CD x1e3 per pair on squared distances)")


if __name__ == "__main__":
    main()
