"""One table of several ``xmfnet eval`` runs on the same split: the partial, then each model.

Usage: python tools/demo/table.py NAME=EVAL_DIR [NAME=EVAL_DIR ...] [--split NAME] [--out table.md]

Each EVAL_DIR holds an ``xmfnet eval`` metrics.json. The runs must have scored the same pairs
(the same pair count and the same partial-as-completion baseline, which is checked): the
table's first row is that baseline, the partial as the user has it scored as the completion,
then one row per run, CD x10^3 and F-score@0.001 as means over categories.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", help="NAME=EVAL_DIR")
    ap.add_argument("--split", default="test", help="what the pairs are, for the header")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows, baseline, pairs = [], None, None
    for item in args.runs:
        name, sep, folder = item.partition("=")
        if not sep:
            sys.exit(f"{item}: expected NAME=EVAL_DIR")
        path = Path(folder) / "metrics.json"
        if not path.is_file():
            sys.exit(f"{path}: no such file (run xmfnet eval --out {folder} first)")
        summary = json.loads(path.read_text())
        base = summary["baseline"]["mean"]
        if baseline is None:
            baseline, pairs = base, summary["overall"]["n"]
        elif summary["overall"]["n"] != pairs or any(not math.isclose(base[k], baseline[k], abs_tol=1e-9) for k in base):
            sys.exit(f"{path}: scored other pairs than the first run ({summary['overall']['n']} pairs, "
                     f"baseline {base} vs {baseline})")
        rows.append((name, summary["mean"]))
    lines = [f"| completion ({pairs} pairs: {args.split}) | CD x1e3 | F-score@0.001 |", "|---|---:|---:|",
             f"| the partial (all its points) | {baseline['cd']:.3f} | {baseline['fscore']:.3f} |"]
    lines += [f"| {name} | {m['cd']:.3f} | {m['fscore']:.3f} |" for name, m in rows]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
