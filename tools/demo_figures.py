"""Picture of a trained model at work: for a few test pairs, the input image, the partial, the
completion and the ground truth, seen from the image's own camera; one pair per category.

Usage: python tools/demo_figures.py --checkpoint RUN/checkpoints/last.pt --shards SHARDS_DIR
           [--split test] [--count 6] [--out completions.png]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch

from vipcdata.drawing import draw_points, labelled_cell
from vipcdata.loaders import ShardStream, StreamConfig
from vipcdata.pairs import PairConfig
from xmfnet.inference import load_model
from xmfnet.metrics import completion_metrics

CELL = 192


def first_per_category(stream, count: int) -> list[dict]:
    """Up to ``count`` pairs (each a dict of one pair's entries), the first pair of each
    category in turn."""
    picked, seen = [], set()
    for batch in stream:
        for i, cat in enumerate(batch["category"]):
            if cat not in seen:
                seen.add(cat)
                picked.append({k: v[i] for k, v in batch.items()})
        if len(picked) >= count:
            break
    return picked[:count]


def _stacked(picked: list[dict]) -> dict:
    return {k: (torch.stack([p[k] for p in picked]) if torch.is_tensor(picked[0][k])
                else [p[k] for p in picked]) for k in picked[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True, help="folder with <split>.json")
    ap.add_argument("--split", default="test")
    ap.add_argument("--count", type=int, default=6)
    ap.add_argument("--out", default="completions.png")
    args = ap.parse_args()

    model = load_model(args.checkpoint)
    cfg = model.config
    pairs = PairConfig(points=cfg.num_points, image_size=224)
    stream = ShardStream(f"{args.shards}/{args.split}.json",
                         StreamConfig(batch_size=args.count, mode="once", shuffle=False,
                                      pairs=pairs))
    batch = _stacked(first_per_category(stream, args.count))
    with torch.no_grad():
        image = None if cfg.unimodal else batch["image"]
        pred = model(batch["partial"], image)
    cd = completion_metrics(pred, batch["gt"])["cd"]
    rows = []
    for i in range(len(pred)):
        K, R, t = (batch[k][i].double().numpy() for k in ("K", "R", "t"))
        rgb = np.round(batch["image"][i].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        cells = [labelled_cell(rgb, f"image {batch['category'][i]}", CELL)]
        for name, pts in (("partial", batch["partial"][i]), ("completion", pred[i]),
                          ("ground truth", batch["gt"][i])):
            cam = pts.double().numpy() @ R.T + t
            text = f"{name} CD {cd[i]:.2f}" if name == "completion" else name
            cells.append(labelled_cell(draw_points(cam, K, 224, 224, radius=1), text, CELL))
        rows.append(np.concatenate(cells, axis=1))
    sheet = np.concatenate(rows, axis=0)
    cv2.imwrite(args.out, sheet[..., ::-1])
    print(f"wrote {args.out} ({len(rows)} pairs; CD x1e3 per pair on squared distances)")


if __name__ == "__main__":
    main()
