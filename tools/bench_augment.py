"""Time per sample of the augmentations on contract batches: the weakly supervised ones
(vipcdata.augment) and image realism (vipcdata.streaming.realism).

    python tools/bench_augment.py [--repeats 7] [--threads 1] [--batch-size 32] [--points 2048]

Each variant runs on a (B, N, 3) batch of partial-like clouds (a noisy half sphere: a partial seen
from one side) and, for mixup, 224 px images and silhouettes; one warm-up call, then the median
of ``--repeats`` timed calls, each with its own seed. Target (the issue): a few ms per sample at
most.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from vipcdata.augment import Mixup, Resample
from vipcdata.streaming.realism import (Backgrounds, CalibrationError, Lighting, Occluders,
                                        ThresholdSilhouette)


def half_spheres(batch: int, n: int, generator: torch.Generator) -> torch.Tensor:
    d = torch.randn(batch, n, 3, generator=generator)
    d = d / d.norm(dim=-1, keepdim=True)
    d[..., 2] = d[..., 2].abs()
    return d + 0.01 * torch.randn(batch, n, 3, generator=generator)


def timed(fn, repeats: int) -> float:
    fn(0)
    times = []
    for seed in range(1, repeats + 1):
        start = time.perf_counter()
        fn(seed)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (a loader worker: 1)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--points", type=int, default=2048)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    B, N = args.batch_size, args.points
    g = torch.Generator().manual_seed(0)
    pts = half_spheres(B, N, g)
    yy, xx = torch.meshgrid(torch.arange(224), torch.arange(224), indexing="ij")
    blob = ((((yy - 112) / 70.0) ** 2 + ((xx - 112) / 50.0) ** 2) <= 1).float()  # an object
    batch = {"partial": pts, "gt": half_spheres(B, N, g), "image": torch.rand(B, 3, 224, 224),
             "silhouette": blob.expand(B, 1, 224, 224).clone(),
             "K": torch.eye(3).expand(B, 3, 3).clone(), "R": torch.eye(3).expand(B, 3, 3).clone(),
             "t": torch.zeros(B, 3)}
    variants = {f"Resample({m!r}, sampling={s!r})": Resample(method=m, sampling=s)
                for m in ("viewpoint", "halfspace") for s in ("random", "fps")}
    variants.update({f"Mixup(sampling={s!r})": Mixup(sampling=s) for s in ("random", "fps")})
    variants.update({"Lighting()": Lighting(), "Backgrounds('solid')": Backgrounds("solid"),
                     "Backgrounds('texture')": Backgrounds("texture"), "Occluders()": Occluders(),
                     "CalibrationError()": CalibrationError(),
                     "ThresholdSilhouette()": ThresholdSilhouette()})
    print(f"B={B}, N={N}, torch {torch.__version__}, {args.threads} thread(s), median of "
          f"{args.repeats}")
    print("| augmentation | ms per batch | ms per sample |\n|---|---|---|")
    for name, aug in variants.items():
        if isinstance(aug, Resample):
            def fn(seed, aug=aug):
                aug(pts, torch.Generator().manual_seed(seed))
        else:
            def fn(seed, aug=aug):
                aug(batch, torch.Generator().manual_seed(seed))
        t = timed(fn, args.repeats)
        print(f"| `{name}` | {t * 1e3:.1f} | {t * 1e3 / B:.2f} |")


if __name__ == "__main__":
    main()
