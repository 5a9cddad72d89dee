"""Measure the two weight initialisations (`--init default` vs `--init reference`) side by side.

Usage:
    python tools/studies/compare_init.py --shards SHARDS --out DIR [--preset small] [--seeds 0,1,2]
        [--epochs 6] [--batch-size 16] [--milestones 4] [--workers 2]

Trains one model per (init, seed) with `xmfnet train` on SHARDS' train split, evaluates each
with `xmfnet eval` on the test split, and writes DIR/init.json and DIR/init.md: CD x 10^3 and
F-score@0.001 (category means) per run and mean +- std per init. Resumable: finished runs and
evaluations are kept and skipped.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", required=True)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--milestones", default="4")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cli = [sys.executable, "-m", "xmfnet.cli"]
    rows = []
    for init in ("default", "reference"):
        for seed in (int(s) for s in args.seeds.split(",")):
            run_dir = args.out / f"{init}-seed{seed}"
            metrics = run_dir / "eval" / "metrics.json"
            if not metrics.exists():
                run(cli + ["train", "--shards", args.shards, "--out", str(run_dir), "--preset", args.preset,
                           "--init", init, "--seed", str(seed), "--epochs", str(args.epochs),
                           "--batch-size", str(args.batch_size), "--milestones", args.milestones,
                           "--workers", str(args.workers), "--no-progress"])
                run(cli + ["eval", "--checkpoint", str(run_dir / "checkpoints" / "last.pt"), "--shards", args.shards,
                           "--out", str(run_dir / "eval"), "--workers", str(args.workers)])
            mean = json.loads(metrics.read_text())["mean"]
            rows.append({"init": init, "seed": seed, "cd": mean["cd"], "fscore": mean["fscore"]})
    lines = [f"`{args.preset}` preset, {args.epochs} epochs, batch {args.batch_size}, lr / 10 at {args.milestones}; "
             "test split, category means", "", "| init | seeds | CD x10^3 | F-score@0.001 |", "|---|---|---|---|"]
    for init in ("default", "reference"):
        mine = [r for r in rows if r["init"] == init]
        cd = [r["cd"] for r in mine]
        fs = [r["fscore"] for r in mine]
        sd = (lambda v: statistics.stdev(v) if len(v) > 1 else 0.0)
        lines.append(f"| {init} | {len(mine)} | {statistics.mean(cd):.3f} +- {sd(cd):.3f} "
                     f"| {statistics.mean(fs):.3f} +- {sd(fs):.3f} |")
    lines += ["", "| init | seed | CD x10^3 | F-score |", "|---|---|---|---|"]
    lines += [f"| {r['init']} | {r['seed']} | {r['cd']:.3f} | {r['fscore']:.3f} |" for r in rows]
    (args.out / "init.json").write_text(json.dumps(rows, indent=2))
    (args.out / "init.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
