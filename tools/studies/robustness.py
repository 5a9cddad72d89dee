"""How XMFnet holds up when the data stop being clean: the tables of docs/ROBUSTNESS.md.

    python tools/studies/robustness.py --work robustness [--seeds 0,1] [--epochs 6] [--objects 8]

Generates the bundled procedural shapes (``--objects`` per category, 8 categories) once and
shards them with their depth maps (``vipc shard --depth``), so one clean tree gives every
partial: the stored ones, exact depth-map partials and the kinect-like sensor's (both measured
in the loader, ``--sensor``). Trains the small network per seed: supervised on clean data, with
image realism (lighting, textured backgrounds, occluders) and on kinect-like partials (fresh
noise every epoch); weakly supervised (rendering loss) on clean data, with calibration error in
the rendering loss's cameras, and on textured backgrounds with the stored silhouettes or with
the paper's image-thresholded ones. Evaluates every model on the test split under each
perturbation. Every step is a CLI command (printed), skipped when its output exists, so the
tool resumes. Writes ``results.json``, ``table.md`` and ``examples.png`` into ``--work``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

# name -> (--mode, extra `xmfnet train` arguments)
TRAININGS = {
    "clean": ("supervised", []),
    "realism": ("supervised", ["--realism", "lighting,backgrounds,occluders"]),
    "kinect-like partials": ("supervised", ["--sensor", "kinect-like", "--sensor-noise", "per-epoch"]),
    "weak": ("weak", []),
    "weak calibration-error": ("weak", ["--realism", "calibration"]),
    "weak backgrounds": ("weak", ["--realism", "backgrounds"]),
    "weak backgrounds threshold-silhouettes": (
        "weak", ["--realism", "backgrounds", "--silhouette-source", "threshold"]),
}
EXACT_DEPTH = {"name": "exact-depth"}  # every error off: back-projection of the depth map
EVALS = {  # name -> extra `xmfnet eval` arguments ({exact} is the exact-depth sensor file)
    "clean": [],
    "lighting": ["--realism", "lighting"],
    "backgrounds": ["--realism", "backgrounds"],
    "occluders": ["--realism", "occluders"],
    "all images": ["--realism", "lighting,backgrounds,occluders"],
    "depth partials": ["--sensor", "{exact}"],
    "kinect-like partials": ["--sensor", "kinect-like"],
}
WEAK_EVALS = ("clean", "backgrounds")  # the weak trainings change the loss, not the inputs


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
    ap.add_argument("--only", help="Train only these (comma-separated names of TRAININGS); the "
                    "tables still report every finished run.")
    args = ap.parse_args(argv)
    work, py = args.work, sys.executable
    seeds = [int(s) for s in args.seeds.split(",")]
    only = set(args.only.split(",")) if args.only else set(TRAININGS)
    if only - set(TRAININGS):
        ap.error(f"unknown trainings {sorted(only - set(TRAININGS))}; choose from {list(TRAININGS)}")
    t0 = time.time()
    tree, shards = work / "data" / "clean", work / "shards" / "clean"
    run([py, "-m", "vipcdata.cli", "generate", "--procedural", f"all:{args.objects}",
         "--out", str(tree), "--workers", str(args.workers), "--no-progress"], tree / "test_list.txt")
    run([py, "-m", "vipcdata.cli", "shard", "--src", str(tree), "--out", str(shards), "--depth",
         "--workers", str(args.workers), "--no-progress"], shards / "test.json")
    exact = work / "exact-depth.json"
    exact.write_text(json.dumps(EXACT_DEPTH))
    results = []
    for seed in seeds:  # seed-major: a stopped run leaves whole seeds, not whole trainings, missing
        for train_name, (mode, extra) in TRAININGS.items():
            tag = f"{train_name.replace(' ', '_')}-{seed}"
            out = work / "runs" / tag
            if train_name not in only and not (out / "done").exists():
                continue
            run([py, "-m", "xmfnet.cli", "train", "--shards", str(shards), "--out", str(out),
                 "--mode", mode, "--preset", "small", "--epochs", str(args.epochs),
                 "--batch-size", "16", "--milestones", str(max(1, args.epochs - 2)),
                 "--workers", str(args.workers), "--seed", str(seed), *extra,
                 "--no-progress"], out / "done")
            (out / "done").touch()
            for eval_name in (EVALS if mode == "supervised" else WEAK_EVALS):
                dest = work / "evals" / tag / eval_name.replace(" ", "_")
                flags = [str(exact) if f == "{exact}" else f for f in EVALS[eval_name]]
                run([py, "-m", "xmfnet.cli", "eval", "--checkpoint", str(out / "checkpoints" / "last.pt"),
                     "--shards", str(shards), "--workers", str(args.workers), *flags,
                     "--out", str(dest)], dest / "metrics.json")
                m = json.loads((dest / "metrics.json").read_text())
                results.append({"train": train_name, "seed": seed, "eval": eval_name,
                                "cd": m["mean"]["cd"], "f": m["mean"]["fscore"],
                                "baseline_cd": m["baseline"]["mean"]["cd"],
                                "baseline_f": m["baseline"]["mean"]["fscore"]})
    (work / "results.json").write_text(json.dumps(results, indent=1))
    head = (f"Small preset, {args.epochs} epochs, seeds {args.seeds}, {args.objects} objects per "
            f"category; CD x10^3 / F-score@0.001 on the test split, mean +- std over seeds; "
            f"{(time.time() - t0) / 60:.0f} min for this call.")
    done = {r["train"] for r in results}
    sup = [t for t in TRAININGS if t in done and TRAININGS[t][0] == "supervised"]
    weak = [t for t in TRAININGS if t in done and TRAININGS[t][0] == "weak"]
    lines = [head, ""] + table(results, sup, list(EVALS)) + [""] + table(results, weak, list(WEAK_EVALS))
    (work / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    examples(work)


def table(results: list[dict], trainings: list[str], evals: list[str]) -> list[str]:
    """Markdown rows: one per evaluation, the baseline then one column per training."""
    if not trainings:
        return []

    def cell(rows, key):
        vals = [r[key] for r in rows]
        sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
        return f"{statistics.mean(vals):.2f} +- {sd:.2f}" if key == "cd" else \
            f"{statistics.mean(vals):.3f} +- {sd:.3f}"

    lines = ["| evaluated on | baseline (the stored partial as completion) | "
             + " | ".join(f"trained {t}" for t in trainings) + " |",
             "|---|---|" + "---|" * len(trainings)]
    for eval_name in evals:
        rows = [r for r in results if r["eval"] == eval_name and r["train"] in trainings]
        if not rows:
            continue
        cells = [f"{rows[0]['baseline_cd']:.2f} / {rows[0]['baseline_f']:.3f}"]
        for t in trainings:
            mine = [r for r in rows if r["train"] == t]
            cells.append(f"{cell(mine, 'cd')} / {cell(mine, 'f')}" if mine else "")
        lines.append(f"| {eval_name} | " + " | ".join(cells) + " |")
    return lines


def examples(work: Path) -> None:
    """One test pair: its image under each perturbation, and its partial as stored, from the
    exact depth map and through the kinect-like sensor."""
    import numpy as np

    from vipcdata.drawing import draw_points, labelled_cell, stack_rows, write_sheet
    from vipcdata.loaders import ShardStream, StreamConfig
    from vipcdata.pairs import PairConfig
    from vipcdata.sensors import PRESETS, SensorModel
    from vipcdata.streaming.realism import realism_transforms

    def first(data, transforms=(), sensor=None):
        cfg = StreamConfig(batch_size=1, mode="once", shuffle=False, transforms=transforms,
                           pairs=PairConfig(policy="aligned", points=2048, sensor=sensor))
        return next(iter(ShardStream(work / "shards" / data / "test.json", cfg)))

    images = []
    for name, spec in (("clean", "none"), ("lighting", "lighting"),
                       ("backgrounds", "backgrounds"), ("occluders", "occluders"),
                       ("all", "lighting,backgrounds,occluders")):
        b = first("clean", realism_transforms(spec))
        images.append(labelled_cell((b["image"][0].permute(1, 2, 0).numpy() * 255)
                                    .round().astype(np.uint8), name))
    clouds = []
    for name, sensor in (("stored", None), ("exact depth", SensorModel(name="exact-depth")),
                         ("kinect-like", PRESETS["kinect-like"])):
        b = first("clean", sensor=sensor)
        cam = (b["partial"][0] @ b["R"][0].T + b["t"][0]).double().numpy()
        size = b["image"].shape[-1]
        clouds.append(labelled_cell(draw_points(cam, b["K"][0].double().numpy(), size, size),
                                    f"partial: {name}"))
    write_sheet(work / "examples.png", stack_rows([np.concatenate(images, 1),
                                                  np.concatenate(clouds, 1)]))


if __name__ == "__main__":
    main()
