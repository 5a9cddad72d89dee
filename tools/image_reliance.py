"""Does a multimodal model use its image? Test-split CD and F-score with each pair's own image,
with the image of another pair of the batch (another object, mostly another category), and with
a black image.

Usage: python tools/image_reliance.py --checkpoint RUN/checkpoints/last.pt --shards SHARDS_DIR [--split test]

A model that reads the image gets worse with the wrong one; one that ignores it scores the same.
"""

from __future__ import annotations

import argparse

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
    if cfg.unimodal:
        raise SystemExit(f"{args.checkpoint}: a unimodal model reads no image")
    stream = open_stream(args.shards, args.split, StreamConfig(batch_size=32, mode="once", shuffle=False,
                                                               pairs=pair_config(cfg)))
    sums: dict[str, dict[str, list[float]]] = {}
    with torch.no_grad():
        for batch in stream:
            image = batch["image"]
            # The stream is sorted by object, so a shift by half the batch lands on another object.
            for name, img in (("own image", image), ("another pair's image", image.roll(len(image) // 2, 0)),
                              ("black image", torch.zeros_like(image))):
                m = completion_metrics(model(batch["partial"], img), protocol_gt(batch["gt"]))
                for k in ("cd", "fscore"):
                    sums.setdefault(name, {}).setdefault(k, []).extend(m[k].tolist())
    print("| image | CD x1e3 | F-score |\n|---|---:|---:|")
    for name, d in sums.items():
        print(f"| {name} | {sum(d['cd']) / len(d['cd']):.3f} | {sum(d['fscore']) / len(d['fscore']):.3f} |")


if __name__ == "__main__":
    main()
