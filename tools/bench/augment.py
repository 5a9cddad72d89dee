"""Time per sample of the augmentations: the weakly supervised ones (vipcdata.augment) on contract
batches, and image realism (vipcdata.streaming.realism) on real 224 px pairs, both ways it runs.

    python tools/bench/augment.py [--repeats 7] [--threads 1] [--batch-size 32] [--points 2048]
                                  [--work /tmp/vipc_bench_augment] [--backgrounds-dir DIR]
    python tools/bench/augment.py --sensors [--repeats 7] [--points 2048]

Point augmentations run on a (B, N, 3) batch of partial-like clouds (a noisy half sphere: a
partial seen from one side) and, for mixup, 224 px images and silhouettes; one warm-up call,
then the median of ``--repeats`` timed calls, each with its own seed. Target (the issue): a few
ms per sample at most.

Image realism runs on B pairs of real renders: ``vipc generate`` defaults at 8 views for 4
procedural objects (made once under ``--work``, sharded, the pairs made by the stream's own
``make_pair``: stored crops and packed silhouettes). Two groups of interleaved rounds, the
first group's rounds all before the second's, each round timing in turn:

1. ``collate_pairs(pairs, image_dtype="uint8")`` alone (the baseline: clouds, cameras and the
   composition on black), the composition on black alone (``vipcdata.images.composite`` per
   pair, for scale), and the collation with each realism set through ``PairRealism`` (the pair
   path, what a stream runs for realism at the head of its transforms); the added cost is
   median(with) - median(without);
2. the float32 contract batch alone and then through the same transforms as batch transforms
   (the float path, what runs for realism after another transform), added cost alike.

Backgrounds ``images`` crop from ``--backgrounds-dir`` (default: 4 generated 400 x 300 noise
photographs). Target (the issue): 0.2 ms per pair.

``--sensors`` times the loader's sensor partials instead (``PairConfig.sensor``): a procedural
tree (224 px, ``--points`` per partial, depth-map partials) sharded with ``--depth``, every pair
of it made by ``make_pair`` without a sensor and with each preset, alternating; per pair the
median over ``--repeats`` passes, and what the sensor adds to it. Target (the issue): 0.2 ms
per pair.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from vipcdata.augment import Mixup, Resample
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.images import composite
from vipcdata.pairs import PairConfig, collate_pairs, expand
from vipcdata.storage.codec import decode_sample
from vipcdata.storage.shards import ShardConfig, shard_tree
from vipcdata.streaming.realism import (
    Backgrounds,
    CalibrationError,
    Lighting,
    Occluders,
    PairRealism,
    ThresholdSilhouette,
    realism_transforms,
)
from vipcdata.streaming.shardlist import shards_from_manifest
from vipcdata.streaming.stream import read_segment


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


def bench_sensors(repeats: int, points: int) -> None:
    import tempfile

    from vipcdata.sensors import PRESETS
    from vipcdata.storage.hdf5 import HDF5Objects
    from vipcdata.storage.tree import SplitSpec
    from vipcdata.streaming.pairs import PreparedObject, make_pair

    tasks = procedural_tasks([(c, 1) for c in ("chair", "airplane", "table", "lamp")], 0)
    quiet = lambda m: None  # noqa: E731
    with tempfile.TemporaryDirectory() as tmp:
        tree, out = Path(tmp) / "tree", Path(tmp) / "shards"
        generate(tasks, tree, GenerateConfig(views=8, points=points, partial_method="depth"),
                 progress=False, log=quiet)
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
    print(f"{pairs} pairs (224 px, {points} points; {int(np.median(covered))} covered pixels "
          f"per view, median), median of {repeats} passes")
    print("| sensor | ms per pair | added ms per pair | ratio |\n|---|---|---|---|")
    for name, times in per_pair.items():
        t = statistics.median(times)
        print(f"| {name} | {t * 1e3:.3f} | {(t - base) * 1e3:.3f} | {t / base:.2f} |")


def point_augmentations(args) -> None:
    B, N = args.batch_size, args.points
    g = torch.Generator().manual_seed(0)
    pts = half_spheres(B, N, g)
    yy, xx = torch.meshgrid(torch.arange(224), torch.arange(224), indexing="ij")
    blob = ((((yy - 112) / 70.0) ** 2 + ((xx - 112) / 50.0) ** 2) <= 1).float()  # an object
    batch = {"partial": pts, "gt": half_spheres(B, N, g), "image": torch.rand(B, 3, 224, 224),
             "silhouette": blob.expand(B, 1, 224, 224).clone()}
    variants = {f"Resample({m!r}, sampling={s!r})": Resample(method=m, sampling=s)
                for m in ("viewpoint", "halfspace") for s in ("random", "fps")}
    variants.update({f"Mixup(sampling={s!r})": Mixup(sampling=s) for s in ("random", "fps")})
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


def real_pairs(work: Path, count: int, cfg: PairConfig) -> list[dict]:
    """``count`` pairs of 224 px renders (made once under ``work``)."""
    tree, shards = work / "tree", work / "shards"
    if not (shards / "train.json").is_file():
        tasks = procedural_tasks([(c, 1) for c in ("airplane", "chair", "car", "lamp")], seed=0)
        generate(tasks, tree, GenerateConfig(views=8), workers=1, progress=False)
        shard_tree(tree, shards, ShardConfig(), workers=1, progress=False)
    pairs = []
    while len(pairs) < count:  # both splits, again until there are enough
        for manifest in sorted(shards.glob("*.json")):
            for info in shards_from_manifest(manifest):
                for raw in read_segment(info):
                    sample = decode_sample(raw, info.url)
                    pairs += [s.make() for s in expand(sample, cfg, seed=len(pairs))]
    return pairs[:count]


def photographs(work: Path) -> str:
    folder = work / "photos"
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(4):
        noise = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"{k}.png"), cv2.GaussianBlur(noise, (0, 0), 4))
    return str(folder)


def image_realism(args) -> None:
    B, work = args.batch_size, Path(args.work)
    cfg = PairConfig(points=args.points)
    pairs = real_pairs(work, B, cfg)
    folder = args.backgrounds_dir or photographs(work)
    sets = {"Lighting()": (Lighting(),), "Backgrounds('solid')": (Backgrounds("solid"),),
            "Backgrounds('texture')": (Backgrounds("texture"),),
            "Backgrounds('images')": (Backgrounds("images", folder),),
            "Occluders()": (Occluders(),), "CalibrationError()": (CalibrationError(),),
            "ThresholdSilhouette()": (ThresholdSilhouette(),),
            "lighting,backgrounds,occluders": realism_transforms(
                "lighting,backgrounds,occluders"),
            "all + ThresholdSilhouette()": realism_transforms("all") + (ThresholdSilhouette(),),
            "all (photographs) + ThresholdSilhouette()": realism_transforms("all", folder) +
            (ThresholdSilhouette(),)}
    size = pairs[0]["image_size"]
    canvas = np.empty((3, size, size), np.uint8)

    def compose(seed):
        for q in pairs:
            composite(q["image"], cfg.background, canvas, at=q["image_at"])

    def pair_path(transforms):
        def run(seed):
            collate_pairs(pairs, cfg, "uint8", realism=PairRealism(
                transforms, torch.Generator().manual_seed(seed)) if transforms else None)
        return run

    def float_path(transforms):
        def run(seed):
            batch, g = collate_pairs(pairs, cfg), torch.Generator().manual_seed(seed)
            for t in transforms:
                batch = t(batch, g)
        return run

    # Two groups timed one after the other, each in interleaved rounds (other load hits a
    # variant and its baseline alike): the pair path's rows away from the float path's 20 MB
    # batches, which a worker running realism alone never makes (they evicted its caches).
    pair_runs = {"compose": compose, "uint8": pair_path(())}
    float_runs = {"float32": float_path(())}
    for name, ts in sets.items():
        pair_runs[("pair", name)], float_runs[("float", name)] = pair_path(ts), float_path(ts)
    times = {}
    for runs in (pair_runs, float_runs):
        for fn in runs.values():  # warm-up: banks, pools, caches
            fn(0)
        times.update({k: [] for k in runs})
        for seed in range(1, args.repeats + 1):
            for k, fn in runs.items():
                start = time.perf_counter()
                fn(seed)
                times[k].append(time.perf_counter() - start)
    ms = {k: statistics.median(v) * 1e3 / B for k, v in times.items()}
    print(f"\n{B} pairs of 224 px renders, median of {args.repeats} interleaved rounds (pair "
          f"path and float path timed apart), ms per pair: composition on black "
          f"{ms['compose']:.3f}, uint8 collation (with it) "
          f"{ms['uint8']:.3f}, float32 collation {ms['float32']:.3f}\n")
    print("| transforms | float32 batch transforms: added ms per sample | pair path (uint8): "
          "added ms per pair | float / pair | pair added / composition on black |")
    print("|---|---|---|---|---|")
    for name in sets:
        fl = ms[("float", name)] - ms["float32"]
        pa = ms[("pair", name)] - ms["uint8"]
        ratio = f"{fl / pa:.1f}" if pa > 0.005 else "-"
        print(f"| `{name}` | {fl:.3f} | {pa:.3f} | {ratio} | {pa / ms['compose']:.2f} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (a loader worker: 1)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--work", default="/tmp/vipc_bench_augment",
                    help="where the renders for the realism rows are made, once")
    ap.add_argument("--backgrounds-dir", help="photographs for Backgrounds('images')")
    ap.add_argument("--sensors", action="store_true",
                    help="Time PairConfig.sensor per pair instead (see above).")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.sensors:
        return bench_sensors(args.repeats, args.points)
    cv2.setNumThreads(1)  # as in a loader worker
    print(f"B={args.batch_size}, N={args.points}, torch {torch.__version__}, {args.threads} "
          f"thread(s), median of {args.repeats}")
    point_augmentations(args)
    image_realism(args)


if __name__ == "__main__":
    main()
