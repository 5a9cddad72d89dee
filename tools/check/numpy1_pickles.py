"""Load a tree's `.dat` pickles with another Python (e.g. one with numpy 1.x, as the authors'
code pins numpy 1.22) using plain ``pickle.load``, as their loader does.

Usage:
    python tools/check/numpy1_pickles.py --python /path/to/numpy1-env/bin/python TREE [--limit N]

Prints that interpreter's numpy version and how many files loaded as (N, 3) float32 arrays;
exits 1 if any failed (e.g. "No module named 'numpy._core'" for pickles written under numpy 2
by an earlier version of this toolkit: `vipc repair-pickles TREE` fixes those).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import json, pickle, sys
import numpy as np
ok, failed = 0, []
for path in sys.argv[1:]:
    try:
        with open(path, "rb") as f:
            arr = pickle.load(f)
        assert arr.dtype == np.float32 and arr.ndim == 2 and arr.shape[1] == 3, (arr.dtype, arr.shape)
        ok += 1
    except Exception as e:
        failed.append(f"{path}: {type(e).__name__}: {e}")
print(json.dumps({"numpy": np.__version__, "ok": ok, "failed": failed}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tree", type=Path)
    parser.add_argument("--python", required=True, help="the interpreter to load them with")
    parser.add_argument("--limit", type=int, default=0, help="check at most N files (0: all)")
    args = parser.parse_args()
    files = sorted(str(p) for d in ("ShapeNetViPC-Partial", "ShapeNetViPC-GT") for p in (args.tree / d).rglob("*.dat"))
    files = files[: args.limit] if args.limit else files
    if not files:
        print(f"{args.tree}: no .dat files", file=sys.stderr)
        return 2
    out = subprocess.run([args.python, "-c", _CHILD, *files], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"numpy {result['numpy']}: {result['ok']} of {len(files)} files loaded")
    for line in result["failed"][:10]:
        print("  " + line)
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
