"""How closely a network can fit a few pairs' GTs when trained on them alone: its decoder's capacity.

Usage: python tools/fit_capacity.py --shards SHARDS_DIR [--pairs 32] [--steps 150]
       [--variant NAME ...]

Each variant (a preset with field overrides, ``VARIANTS``) is trained with the supervised L1
Chamfer on the same ``--pairs`` training pairs (aligned views, batch 8, Adam 1e-3), then scored on
those pairs (CD x1e3 / F-score@0.001 against their GT). A network that cannot fit pairs it has
seen hundreds of times cannot make precise completions of new ones; the weak networks copy
no input points (``keep_points=0``), so all of their precision comes from the decoder.
"""

from __future__ import annotations

import argparse
import time

import torch

from vipcdata.loaders import StreamConfig
from vipcdata.streaming.source import open_stream
from xmfnet.config import get_config
from xmfnet.losses import chamfer_l1
from xmfnet.metrics import completion_metrics
from xmfnet.nn import XMFnet
from xmfnet.run import pair_config

VARIANTS = {
    "small-2048in-weak": ("small-2048in-weak", {}),
    "small-2048in-weak 128 tokens": ("small-2048in-weak", {"encoder_points": (512, 128)}),
    "small-2048in-weak 128 tokens 8x256": ("small-2048in-weak", {"encoder_points": (512, 128),
                                                                "decoder_branches": 8, "decoder_points": 256}),
    "small-2048in (keeps 1024 input points)": ("small-2048in", {}),
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shards", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--pairs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    args = ap.parse_args()
    cfg0 = get_config("small-2048in")
    stream = open_stream(args.shards, args.split, StreamConfig(
        batch_size=args.pairs, mode="once", shuffle=True, seed=0, pairs=pair_config(cfg0, "aligned")))
    data = next(iter(stream))
    print("| network | parameters | CD x1e3 | F-score | s / step |\n|---|---:|---:|---:|---:|")
    for name in args.variant or VARIANTS:
        preset, overrides = VARIANTS[name]
        torch.manual_seed(0)
        model = XMFnet(get_config(preset, **overrides))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        g = torch.Generator().manual_seed(0)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            idx = torch.randperm(args.pairs, generator=g)[:8]
            model.train()
            loss = chamfer_l1(model(data["partial"][idx], data["image"][idx]), data["gt"][idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        per_step = (time.perf_counter() - t0) / args.steps
        model.eval()
        with torch.no_grad():
            m = completion_metrics(model(data["partial"], data["image"]), data["gt"])
        params = sum(p.numel() for p in model.parameters())
        print(f"| {name} | {params:,} | {m['cd'].mean():.2f} | {m['fscore'].mean():.3f} | {per_step:.2f} |",
              flush=True)


if __name__ == "__main__":
    main()
