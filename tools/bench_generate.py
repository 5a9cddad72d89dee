"""Benchmark `vipc generate` on one CPU core: seconds per object (24 views, 224 px, 2048 points),
views/s and the split between loading, sampling, rendering, visibility/depth and encoding.

Usage: python tools/bench_generate.py [--repeats 5] [--views 24] [--markdown]

Pins itself to one core (and Mesa's llvmpipe to one thread) so the numbers are per core.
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


def bench(task_factory, cfg, repeats: int):
    from vipcdata.generation.generate import build_object, commit_object

    totals, stages = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats + 1):  # the first run warms the GL context up
            task = task_factory(r)
            timings: dict = {}
            t0 = time.perf_counter()
            files = build_object(task, cfg, timings)
            t1 = time.perf_counter()
            commit_object(Path(tmp), task.key, files)
            timings["write"] = time.perf_counter() - t1
            if r:
                totals.append(time.perf_counter() - t0)
                stages.append(timings)
    median = statistics.median(totals)
    split = {k: statistics.median(s[k] for s in stages) for k in stages[0]}
    return median, split


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    from vipcdata.generation.generate import GenerateConfig, Task, procedural_tasks
    from vipcdata.generation.meshes import MeshSource
    from vipcdata.layout import ObjectKey

    cfg = GenerateConfig(views=args.views)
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
            median, split = bench(factory, cfg, args.repeats)
            rows.append((name, median, split))

    stages = list(rows[0][2])
    header = ["case", "s/object", "views/s", "objects/s"] + [f"{s} s" for s in stages]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, median, split in rows:
        cells = [name, f"{median:.3f}", f"{args.views / median:.0f}", f"{1 / median:.2f}"]
        cells += [f"{split[s]:.3f}" for s in stages]
        lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines))
    if not args.markdown:
        print(f"\n{args.views} views, {cfg.size} px, {cfg.points} points; medians of "
              f"{args.repeats} objects; one core ({sys.platform})", file=sys.stderr)


if __name__ == "__main__":
    main()
