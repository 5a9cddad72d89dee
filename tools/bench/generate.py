"""Benchmark `vipc generate`: per object on one core, or the executors side by side.

    python tools/bench/generate.py [--repeats 5] [--views 24] [--markdown]
    python tools/bench/generate.py --partial-method depth [--sensor none,kinect-like]
    python tools/bench/generate.py --executors [--objects 16] [--workers 2] [--repeats 3]

The first form pins itself to one core (and Mesa's llvmpipe to one thread): seconds per object
(24 views, 224 px, 2048 points), views/s and the split between loading, sampling, rendering,
visibility/depth and encoding. With several ``--sensor`` entries the objects are made with each
in turn (alternating, so drift on a busy machine hits them alike) and every row gets its ratio
to the first entry's.

``--executors`` generates the same procedural objects into fresh trees with the local executor
(a spawn pool of ``--workers`` processes) and with Ray (a local Ray of ``--workers`` CPUs,
started once), alternating, and reports the wall time of each run, Ray's overhead against the
local run, Ray's start-up time, its per-task round trip (an empty task) and the bytes written
per object: the inputs of the scaling model in docs/CLUSTER.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def multi_part_mesh(path: Path) -> int:
    """A ~10k-face scene of coloured parts (a stool-like assembly) written as GLB."""
    import numpy as np
    import trimesh

    scene = trimesh.Scene()
    seat = trimesh.creation.icosphere(subdivisions=4)
    seat.apply_scale([1.0, 0.25, 1.0])
    parts = [seat]
    for k in range(4):
        a = np.pi / 2 * k + np.pi / 4
        leg = trimesh.creation.cylinder(0.06, 1.4, sections=96)
        leg.apply_translation([0.6 * np.cos(a), -0.8, 0.6 * np.sin(a)])
        parts.append(leg)
    ring = trimesh.creation.torus(0.62, 0.04, major_sections=96, minor_sections=16)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    ring.apply_translation([0, -1.0, 0])
    parts.append(ring)
    rng = np.random.default_rng(0)
    for p in parts:
        p.visual.face_colors = np.append(rng.integers(60, 230, 3), 255)
        scene.add_geometry(p)
    scene.export(path)
    return sum(len(p.faces) for p in parts)


def bench(task_factory, cfgs: list, repeats: int) -> list:
    """[(median s per object, {stage: median s})] per config, the configs alternating."""
    from vipcdata.generation.generate import build_object, commit_object

    totals = [[] for _ in cfgs]
    stages = [[] for _ in cfgs]
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats + 1):  # the first run warms the GL context up
            task = task_factory(r)
            for c, cfg in enumerate(cfgs):
                timings: dict = {}
                t0 = time.perf_counter()
                files = build_object(task, cfg, timings)
                t1 = time.perf_counter()
                commit_object(Path(tmp) / str(c), task.key, files)
                timings["write"] = time.perf_counter() - t1
                if r:
                    totals[c].append(time.perf_counter() - t0)
                    stages[c].append(timings)
    return [(statistics.median(t), {k: statistics.median(s[k] for s in st) for k in st[0]})
            for t, st in zip(totals, stages)]


def _noop(x):
    return x


def bench_executors(objects: int, workers: int, repeats: int, views: int) -> None:
    import ray

    from vipcdata.executors import Executor, map_objects
    from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks

    cfg = GenerateConfig(views=views)
    tasks = procedural_tasks([("chair", objects // 2), ("airplane", objects - objects // 2)], 0)
    t0 = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    startup = time.perf_counter() - t0
    runs = {"local": [], "ray": []}
    executors = {"local": Executor(workers=workers), "ray": Executor(kind="ray")}
    written = 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for name in (("local", "ray") if r % 2 == 0 else ("ray", "local")):
                out = Path(tmp) / f"{name}{r}"
                t = time.perf_counter()
                generate(tasks, out, cfg, progress=False, log=lambda m: None,
                         executor=executors[name])
                runs[name].append(time.perf_counter() - t)
                written = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    empty = list(range(200))
    t = time.perf_counter()
    list(map_objects(_noop, empty, executors["ray"], ordered=False))
    per_task = (time.perf_counter() - t) / len(empty) * workers
    ray.shutdown()
    med = {k: statistics.median(v) for k, v in runs.items()}
    print(f"{objects} objects x {views} views, {workers} workers, {repeats} runs each "
          f"(alternating), load average {os.getloadavg()[0]:.1f}")
    print("| executor | wall s (median) | runs | core-s per object |\n|---|---|---|---|")
    for k in ("local", "ray"):
        print(f"| {k} | {med[k]:.1f} | {', '.join(f'{x:.1f}' for x in runs[k])} | "
              f"{med[k] * workers / objects:.2f} |")
    print(f"Ray overhead: {100 * (med['ray'] / med['local'] - 1):+.1f}% of the wall time; "
          f"start-up {startup:.1f} s (once per job); an empty task {1e3 * per_task:.1f} "
          f"core-ms; {written / objects / 2**20:.2f} MiB written per object")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--partial-method", default="samples", choices=("samples", "depth"))
    ap.add_argument("--sensor", default="none",
                    help="vipcdata.sensors presets (with depth), comma separated: each row's "
                         "ratio is to the first.")
    ap.add_argument("--executors", action="store_true",
                    help="Local pool against Ray at the same worker count.")
    ap.add_argument("--objects", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.executors:
        return bench_executors(args.objects, args.workers, args.repeats, args.views)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    from vipcdata.generation.generate import GenerateConfig, Task, procedural_tasks
    from vipcdata.generation.meshes import MeshSource
    from vipcdata.layout import ObjectKey

    from vipcdata.sensors import sensor_model

    sensors = args.sensor.split(",")
    cfgs = [GenerateConfig(views=args.views, partial_method=args.partial_method,
                           sensor=sensor_model(name)) for name in sensors]
    cfg = cfgs[0]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        mesh_path = Path(tmp) / "stool.glb"
        faces = multi_part_mesh(mesh_path)

        def mesh_task(r):
            key = ObjectKey("00000000", f"stool{r}")
            return Task(key, source=MeshSource(mesh_path, key.synset, key.model))

        cases = [
            ("procedural chair", lambda r: procedural_tasks([("chair", r + 1)], 0)[r]),
            ("procedural airplane", lambda r: procedural_tasks([("airplane", r + 1)], 0)[r]),
            (f"multi-part mesh, {faces} faces", mesh_task),
        ]
        for name, factory in cases:
            results = bench(factory, cfgs, args.repeats)
            for sensor, (median, split) in zip(sensors, results):
                rows.append((name, sensor, median, split, median / results[0][0]))

    stages = list(rows[0][3])
    header = ["case", "sensor", "s/object", "vs first", "views/s", "objects/s"] + \
        [f"{s} s" for s in stages]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, sensor, median, split, ratio in rows:
        cells = [name, sensor, f"{median:.3f}", f"{ratio:.3f}", f"{args.views / median:.0f}",
                 f"{1 / median:.2f}"]
        cells += [f"{split[s]:.3f}" for s in stages]
        lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines))
    if not args.markdown:
        print(f"\n{args.views} views, {cfg.size} px, {cfg.points} points, partials "
              f"{args.partial_method}, sensor {args.sensor}; medians of "
              f"{args.repeats} objects; one core ({sys.platform})", file=sys.stderr)


if __name__ == "__main__":
    main()
