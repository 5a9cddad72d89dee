"""Time per sample of the augmentations on contract batches: the weakly supervised ones
(vipcdata.augment) and image realism (vipcdata.streaming.realism).

    python tools/bench_augment.py [--repeats 7] [--threads 1] [--batch-size 32] [--points 2048]
    python tools/bench_augment.py --sensors [--repeats 7]

Each variant runs on a (B, N, 3) batch of partial-like clouds (a noisy half sphere: a partial seen
from one side) and, for mixup, 224 px images and silhouettes; one warm-up call, then the median
of ``--repeats`` timed calls, each with its own seed. Target (the issue): a few ms per sample at
most.

``--sensors`` times the loader's sensor partials instead (``PairConfig.sensor``): a procedural
tree (224 px, 2048 points, depth-map partials) sharded with ``--depth``, every pair of it made
by ``make_pair`` without a sensor and with each preset, alternating; per pair the median over
``--repeats`` passes, and what the sensor adds to it. Target (the issue): 0.2 ms per pair.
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


def bench_sensors(repeats: int) -> None:
    import tempfile
    from pathlib import Path

    import numpy as np

    from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
    from vipcdata.sensors import PRESETS
    from vipcdata.storage.hdf5 import HDF5Objects
    from vipcdata.storage.shards import ShardConfig, shard_tree
    from vipcdata.storage.tree import SplitSpec
    from vipcdata.streaming.pairs import PairConfig, PreparedObject, make_pair

    tasks = procedural_tasks([(c, 1) for c in ("chair", "airplane", "table", "lamp")], 0)
    quiet = lambda m: None  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        tree, out = Path(tmp) / "tree", Path(tmp) / "shards"
        generate(tasks, tree, GenerateConfig(views=8, partial_method="depth"), progress=False,
                 log=quiet)
        shard_tree(tree, out, ShardConfig(formats=("hdf5",), depth=True,
                                          split=SplitSpec(by_object=1.0)),
                   progress=False, log=quiet)
        objects = HDF5Objects(out / "train.h5")
        samples = [objects[k] for k in range(len(objects))]
        for sample in samples:  # in memory: the timings are the pair path's, not HDF5 reads
            sample.partial, sample.gt = sample.partial[()], sample.gt[()]
            sample.images = [bytes(x) for x in sample.images]
            sample.silhouettes = [bytes(x) for x in sample.silhouettes]
            sample.depths = [bytes(x) for x in sample.depths]
        sensors = {"none": None, **PRESETS}
        per_pair = {name: [] for name in sensors}
        pairs = sum(s.views for s in samples)
        for r in range(repeats + 1):
            for name, sensor in sensors.items():
                cfg = PairConfig(policy="aligned", sensor=sensor)
                start = time.perf_counter()
                for sample in samples:
                    obj = PreparedObject(sample, cfg)
                    for v in range(sample.views):
                        obj.reserve(v)
                        make_pair(obj, v, v, r)
                if r:  # the first pass warms up
                    per_pair[name].append((time.perf_counter() - start) / pairs)
        covered = [np.count_nonzero(s.depth_codes(v)[0]) for s in samples
                   for v in range(s.views)]
    base = statistics.median(per_pair["none"])
    print(f"{pairs} pairs (224 px, 2048 points; {int(np.median(covered))} covered pixels per "
          f"view, median), median of {repeats} passes")
    print("| sensor | ms per pair | added ms per pair | ratio |\n|---|---|---|---|")
    for name, times in per_pair.items():
        t = statistics.median(times)
        print(f"| {name} | {t * 1e3:.3f} | {(t - base) * 1e3:.3f} | {t / base:.2f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (a loader worker: 1)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--sensors", action="store_true",
                    help="Time PairConfig.sensor per pair instead (see above).")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.sensors:
        return bench_sensors(args.repeats)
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
