"""How XMFnet holds up when the data stop being clean: the table of docs/ROBUSTNESS.md.

    python tools/robustness.py --work robustness [--seeds 0,1] [--epochs 6] [--objects 8]

Generates the bundled procedural shapes (``--objects`` per category, 8 categories) three ways
from the same objects and cameras: clean (the default partials), with depth-map partials, and
with the kinect-like sensor's depth-map partials; shards them; trains the small network on the
clean shards twice per seed, once on clean images and once with image realism (lighting,
textured backgrounds, occluders); then evaluates every model on the test split clean, under
each image perturbation, and on the depth and sensor partials. Every step is a CLI command
(printed), skipped when its output exists, so the tool resumes. Writes ``results.json``,
``table.md`` and ``examples.png`` into ``--work``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

TRAININGS = {"clean": "none", "realism": "lighting,backgrounds,occluders"}
EVALS = [  # (name, data, --realism)
    ("clean", "clean", "none"),
    ("lighting", "clean", "lighting"),
    ("backgrounds", "clean", "backgrounds"),
    ("occluders", "clean", "occluders"),
    ("all images", "clean", "lighting,backgrounds,occluders"),
    ("depth partials", "depth", "none"),
    ("kinect-like partials", "sensor", "none"),
]
TREES = {"clean": [], "depth": ["--partial-method", "depth"],
         "sensor": ["--partial-method", "depth", "--sensor", "kinect-like"]}


def run(cmd: list[str], done: Path) -> None:
    if done.exists():
        return
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--objects", type=int, default=8, help="Objects per category.")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    work, py = args.work, sys.executable
    seeds = [int(s) for s in args.seeds.split(",")]
    t0 = time.time()
    for name, extra in TREES.items():
        tree = work / "data" / name
        run([py, "-m", "vipcdata.cli", "generate", "--procedural", f"all:{args.objects}",
             "--out", str(tree), "--workers", str(args.workers), "--no-progress", *extra],
            tree / "test_list.txt")
        run([py, "-m", "vipcdata.cli", "shard", "--src", str(tree), "--out",
             str(work / "shards" / name), "--workers", str(args.workers), "--no-progress"],
            work / "shards" / name / "test.json")
    results = []
    for train_name, realism in TRAININGS.items():
        for seed in seeds:
            out = work / "runs" / f"{train_name}-{seed}"
            ckpt = out / "checkpoints" / "last.pt"
            run([py, "-m", "xmfnet.cli", "train", "--shards", str(work / "shards" / "clean"),
                 "--out", str(out), "--preset", "small", "--epochs", str(args.epochs),
                 "--batch-size", "16", "--milestones", str(max(1, args.epochs - 2)),
                 "--workers", str(args.workers), "--seed", str(seed), "--realism", realism,
                 "--no-progress"], out / "done")
            (out / "done").touch()
            for eval_name, data, perturb in EVALS:
                dest = work / "evals" / f"{train_name}-{seed}" / eval_name.replace(" ", "_")
                run([py, "-m", "xmfnet.cli", "eval", "--checkpoint", str(ckpt), "--shards",
                     str(work / "shards" / data), "--workers", str(args.workers),
                     "--realism", perturb, "--out", str(dest)], dest / "metrics.json")
                m = json.loads((dest / "metrics.json").read_text())
                results.append({"train": train_name, "seed": seed, "eval": eval_name,
                                "cd": m["mean"]["cd"], "f": m["mean"]["fscore"],
                                "baseline_cd": m["baseline"]["mean"]["cd"],
                                "baseline_f": m["baseline"]["mean"]["fscore"]})
    (work / "results.json").write_text(json.dumps(results, indent=1))
    lines = [f"Small preset, {args.epochs} epochs, seeds {args.seeds}, {args.objects} objects per "
             f"category; CD x10^3 / F-score@0.001 on the test split, mean +- std over seeds; "
             f"{(time.time() - t0) / 60:.0f} min for this call.", "",
             "| evaluated on | baseline (partial as completion) | "
             + " | ".join(f"trained {t}" for t in TRAININGS) + " |",
             "|---|---|" + "---|" * len(TRAININGS)]

    def cell(rows, key):
        vals = [r[key] for r in rows]
        sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
        return f"{statistics.mean(vals):.2f} +- {sd:.2f}" if key == "cd" else \
            f"{statistics.mean(vals):.3f} +- {sd:.3f}"

    for eval_name, _, _ in EVALS:
        rows = [r for r in results if r["eval"] == eval_name]
        base = rows[0]
        cells = [f"{base['baseline_cd']:.2f} / {base['baseline_f']:.3f}"]
        for t in TRAININGS:
            mine = [r for r in rows if r["train"] == t]
            cells.append(f"{cell(mine, 'cd')} / {cell(mine, 'f')}")
        lines.append(f"| {eval_name} | " + " | ".join(cells) + " |")
    (work / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    examples(work)


def examples(work: Path) -> None:
    """One test pair: its image under each perturbation, and its partial clean / depth /
    kinect-like."""
    import numpy as np

    from vipcdata.drawing import draw_points, labelled_cell, stack_rows, write_sheet
    from vipcdata.loaders import ShardStream, StreamConfig
    from vipcdata.pairs import PairConfig
    from vipcdata.streaming.realism import realism_transforms

    def first(data, transforms=()):
        cfg = StreamConfig(batch_size=1, mode="once", shuffle=False, transforms=transforms,
                           pairs=PairConfig(policy="aligned", points=2048))
        return next(iter(ShardStream(work / "shards" / data / "test.json", cfg)))

    images = []
    for name, spec in (("clean", "none"), ("lighting", "lighting"),
                       ("backgrounds", "backgrounds"), ("occluders", "occluders"),
                       ("all", "lighting,backgrounds,occluders")):
        b = first("clean", realism_transforms(spec))
        images.append(labelled_cell((b["image"][0].permute(1, 2, 0).numpy() * 255)
                                    .round().astype(np.uint8), name))
    clouds = []
    for data in ("clean", "depth", "sensor"):
        b = first(data)
        cam = (b["partial"][0] @ b["R"][0].T + b["t"][0]).double().numpy()
        size = b["image"].shape[-1]
        clouds.append(labelled_cell(draw_points(cam, b["K"][0].double().numpy(), size, size),
                                    f"partial: {data}"))
    write_sheet(work / "examples.png", stack_rows([np.concatenate(images, 1),
                                                  np.concatenate(clouds, 1)]))


if __name__ == "__main__":
    main()
