"""Seconds per training step of candidate networks, to choose a pretraining network from.

Usage: python tools/pretrain/step_cost.py [--batch 16] [--threads 1] [--repeats 3] [--dcd-weight 2]

Each candidate (``CANDIDATES``: a preset with field overrides) runs ``Trainer.train_step`` with the
supervised loss on one fixed random batch (2,048-point partial and GT, 64 px image); the figure
is the median over ``--repeats`` steps after one warm-up step.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from xmfnet.config import get_config
from xmfnet.run import LoopSpec, ModelSpec, RecipeSpec, RunSpec, build

CANDIDATES = {
    "small-2048 (512 in)": ("small-2048", {}),
    "2048 in, pooled to 512 / 128": ("small-2048in", {"encoder_points": (512, 128)}),
    "2048 in, pooled to 256 / 64 (small-2048in)": ("small-2048in", {}),
}


def batch(size: int, image_size: int, generator: torch.Generator) -> dict:
    """A training batch of random unit-sphere clouds and a random image (the trainer's contract)."""
    def cloud():
        d = torch.randn(size, 2048, 3, generator=generator)
        return d / d.norm(dim=-1, keepdim=True)

    return {"partial": cloud(), "gt": cloud(), "image": torch.rand(size, 3, image_size, image_size, generator=generator)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dcd-weight", type=float, default=2.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"| network | parameters | s / step (B={args.batch}, {args.threads} thread(s)) |\n|---|---:|---:|")
    for name, (preset, overrides) in CANDIDATES.items():
        config = get_config(preset, **overrides)
        data = batch(args.batch, config.image_size, torch.Generator().manual_seed(0))
        trainer = build(RunSpec(model=ModelSpec(config=config),
                                recipe=RecipeSpec(options={"supervised_dcd": args.dcd_weight, "amp": "none"}),
                                loop=LoopSpec(device="cpu", progress=False)), batches=[data]).trainer
        times = []
        for _ in range(args.repeats + 1):
            t0 = time.perf_counter()
            trainer.train_step(data)
            times.append(time.perf_counter() - t0)
        params = sum(p.numel() for p in trainer.model.parameters())
        print(f"| {name} | {params:,} | {statistics.median(times[1:]):.2f} |", flush=True)


if __name__ == "__main__":
    main()
