"""Where a supervised model's F-score comes from: precision and recall of its whole output, of the
decoder's points alone and of the partial's points it copies, on a test split.

Usage: python tools/fscore_parts.py --checkpoint RUN/checkpoints/last.pt --shards SHARDS_DIR [--split test]

The copied points alone score what the network-input baseline row scores; the decoder's
points must be both precise (near the surface) and spread over the missing part to add to it.
"""

from __future__ import annotations

import argparse
import json

import torch

from vipcdata.loaders import StreamConfig
from vipcdata.streaming.source import open_stream
from xmfnet.evaluate import protocol_gt
from xmfnet.inference import load_model
from xmfnet.metrics import completion_metrics
from xmfnet.run import pair_config


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--shards", required=True, help="folder with <split>.json")
    ap.add_argument("--split", default="test")
    args = ap.parse_args()
    model = load_model(args.checkpoint)
    cfg = model.config
    if cfg.keep_points == 0:
        raise SystemExit(f"{args.checkpoint}: this network copies no partial points (keep_points=0)")
    stream = open_stream(args.shards, args.split, StreamConfig(batch_size=32, mode="once", shuffle=False,
                                                               pairs=pair_config(cfg)))
    sums: dict[str, dict[str, list[float]]] = {}
    with torch.no_grad():
        for batch in stream:
            pred = model(batch["partial"], None if cfg.unimodal else batch["image"])
            made = pred.shape[1] - cfg.keep_points  # the decoder's points come first
            for part, pts in (("output", pred), ("decoder points", pred[:, :made]),
                              ("copied partial points", pred[:, made:])):
                m = completion_metrics(pts, protocol_gt(batch["gt"]))
                for k in ("cd", "fscore", "precision", "recall"):
                    sums.setdefault(part, {}).setdefault(k, []).extend(m[k].tolist())
    print("| points | count | CD x1e3 | F-score | precision | recall |\n|---|---:|---:|---:|---:|---:|")
    counts = {"output": cfg.output_points, "decoder points": cfg.output_points - cfg.keep_points,
              "copied partial points": cfg.keep_points}
    for part, d in sums.items():
        mean = {k: sum(v) / len(v) for k, v in d.items()}
        print(f"| {part} | {counts[part]} | {mean['cd']:.3f} | {mean['fscore']:.3f} | "
              f"{mean['precision']:.3f} | {mean['recall']:.3f} |")
    print(json.dumps({"pairs": len(sums["output"]["cd"])}))


if __name__ == "__main__":
    main()
