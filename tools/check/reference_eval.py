"""Side-by-side check: ``xmfnet eval`` against the authors' evaluation steps, same pairs.

Usage (needs a checkout of github diegovalsesia/XMFnet and torchvision, CPU is enough):
    python tools/check/reference_eval.py --reference-dir /path/to/XMFnet --tree ROOT \\
        --shards SHARDS --checkpoint CKPT [--split test] [--views aligned|random] [--seed 0]

ROOT is a ShapeNet-ViPC-layout tree (the public release, or ``vipc generate``'s) and SHARDS
its ``vipc shard`` output; CKPT a checkpoint of theirs (``model_state_dict``) or ours. Both
sides get the same pairs and views:

* ours: ``xmfnet eval --pairing reference-aligned`` (``--views aligned``) or ``--pairing
  reference`` (``--views random``: the views our pairing draws from ``--seed``), writing its
  metrics.json / samples.jsonl under ``--out``;
* theirs, from the checkout (``xmfnet/reference_code.py``: their ``ViPCDataLoader``, network and
  ``decoder/utils/utils.py`` with plain-PyTorch stand-ins for the CUDA FPS and Chamfer), the
  steps of their ``eval.py``: the loader's item (image resized to 224, alpha dropped; the GT of
  the image's view; the partial repeated to 3,500 points, moved into the image's view and
  normalised by the GT), FPS of the partial and of the GT to 2,048 points from index 0, their
  network, ``L2_ChamferEval_1000`` and ``F1Score``, for the pairs ours scored (a list file
  written from ours), with ``view_align=True`` or, for random views, their loader's random view
  replaced by the view ours drew for that pair.

Their eval.py averages batch means over shuffled batches of 128 with the last one dropped; here
every pair is scored on its own (their functions on one-cloud batches), so both tables are means
over the same pairs, per category and over categories, and the per-pair scores can be compared.
Prints both tables and the differences; exits 1 when a mean differs by more than ``--tolerance``
(default 1e-4) in CD x 10^3 or F-score, or a pair does (its CD relative to max(1, CD)).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import types
from pathlib import Path

import torch

from xmfnet.checkpoints import load_any, reference_config, to_reference
from xmfnet.evaluate import EvalReport
from xmfnet.metrics import PROTOCOL_POINTS
from xmfnet.reference_code import load_reference_dataset, load_reference_eval, load_reference_network


def run_ours(checkpoint: Path, shards: str, split: str, views: str, seed: int, out: Path,
             batch_size: int, categories: str | None) -> list[dict]:
    """``xmfnet eval`` as a user runs it; returns its samples.jsonl rows."""
    from click.testing import CliRunner

    from xmfnet.cli import main as xmfnet_cli

    args = ["eval", "--checkpoint", str(checkpoint), "--shards", shards, "--split", split,
            "--pairing", "reference-aligned" if views == "aligned" else "reference",
            "--seed", str(seed), "--batch-size", str(batch_size), "--workers", "0",
            "--device", "cpu", "--out", str(out)]
    if categories:
        args += ["--categories", categories]
    result = CliRunner().invoke(xmfnet_cli, args, catch_exceptions=False)
    if result.exit_code != 0:
        raise SystemExit(f"xmfnet eval failed:\n{result.output}")
    return [json.loads(line) for line in (out / "samples.jsonl").read_text().splitlines()]


def reference_state(checkpoint: Path) -> tuple[dict, str]:
    """Their state dict and network variant for ``checkpoint`` (theirs or ours)."""
    config, state, _ = load_any(checkpoint)
    variant = "weak" if config.keep_points == 0 else "supervised"
    if config != reference_config(variant):
        raise SystemExit(f"--checkpoint: {checkpoint} is not one of the authors' two networks "
                         f"(preset paper or paper-weak): their code cannot run it")
    return to_reference(state, config), variant


def run_theirs(reference_dir: Path, tree: Path, checkpoint: Path, samples: list[dict],
               views: str, batch_size: int) -> list[dict]:
    """Their evaluation steps on the pairs of ``samples`` (ours, for their keys and image
    views); one row per pair with category, model, view_partial, view_image, cd, fscore."""
    state, variant = reference_state(checkpoint)
    net = load_reference_network(reference_dir, variant)
    net.load_state_dict(state)
    net.eval()
    utils = load_reference_eval(reference_dir)
    cd_eval, f1 = utils.L2_ChamferEval_1000(), utils.F1Score()
    loader_cls = load_reference_dataset(reference_dir)
    loader_module = sys.modules[loader_cls.__module__]
    order = sorted(samples, key=lambda s: (s["category"], s["model"], s["view_partial"]))
    with tempfile.TemporaryDirectory() as tmp:
        listing = Path(tmp) / "pairs.txt"
        listing.write_text("".join(f"{s['category']};{s['model']};{s['view_partial']:02d}\n" for s in order))
        dataset = loader_cls(str(listing), data_path=str(tree), status="test", view_align=views == "aligned")
    # Their item draws the image view with random.randint(0, 23): give it ours, pair by pair.
    chosen = {"view": 0}
    loader_module.random = types.SimpleNamespace(randint=lambda lo, hi: chosen["view"])
    rows = []
    with torch.no_grad():
        for start in range(0, len(order), batch_size):
            part = order[start:start + batch_size]
            items = []
            for k, s in enumerate(part):
                chosen["view"] = s["view_image"]
                items.append(dataset[start + k])
            image, gt, partial = (torch.stack(x) for x in zip(*items))
            partial = utils.farthest_point_sample(partial, PROTOCOL_POINTS)
            gt = utils.farthest_point_sample(gt, PROTOCOL_POINTS)
            complete = net(partial.permute(0, 2, 1), image)
            fscore = f1(complete, gt)[0]
            for b, s in enumerate(part):
                rows.append({"category": s["category"], "model": s["model"],
                             "view_partial": s["view_partial"], "view_image": s["view_image"],
                             "cd": float(cd_eval(complete[b:b + 1], gt[b:b + 1])), "fscore": float(fscore[b])})
    return rows


def table(name: str, summary: dict) -> list[str]:
    lines = [f"{name}", "| category | n | CD x1e3 | F-score@0.001 |", "|---|---:|---:|---:|"]
    for cat, m in summary["per_category"].items():
        lines.append(f"| {m['name']} | {m['n']} | {m['cd']:.4f} | {m['fscore']:.4f} |")
    lines.append(f"| mean over categories | {summary['overall']['n']} | {summary['mean']['cd']:.4f} | "
                 f"{summary['mean']['fscore']:.4f} |")
    lines.append(f"| mean over samples | {summary['overall']['n']} | {summary['overall']['cd']:.4f} | "
                 f"{summary['overall']['fscore']:.4f} |")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference-dir", required=True, type=Path, help="checkout of diegovalsesia/XMFnet")
    parser.add_argument("--tree", required=True, type=Path, help="the ShapeNet-ViPC-layout tree (their loader reads it)")
    parser.add_argument("--shards", required=True, help="vipc shard output of --tree (xmfnet eval reads it)")
    parser.add_argument("--checkpoint", required=True, type=Path, help="theirs (model_state_dict) or ours")
    parser.add_argument("--split", default="test")
    parser.add_argument("--categories", help="xmfnet eval --categories")
    parser.add_argument("--views", choices=("aligned", "random"), default="aligned",
                        help="aligned (their view_align=True) or random (the views ours draws, given to theirs)")
    parser.add_argument("--seed", type=int, default=0, help="xmfnet eval --seed (the random views)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--tolerance", type=float, default=1e-4)
    parser.add_argument("--out", type=Path, help="where xmfnet eval writes (default: a temporary folder)")
    args = parser.parse_args()
    for path, what in ((args.reference_dir / "eval.py", "--reference-dir"), (args.tree, "--tree"),
                       (args.checkpoint, "--checkpoint")):
        if not path.exists():
            parser.error(f"{what}: {path} does not exist")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "ours"
        ours = run_ours(args.checkpoint, args.shards, args.split, args.views, args.seed, out,
                        args.batch, args.categories)
        meta = json.loads((out / "metrics.json").read_text())
    theirs = run_theirs(args.reference_dir, args.tree, args.checkpoint, ours, args.views, args.batch)
    s_ours = EvalReport([{k: r[k] for k in ("category", "model", "view_partial", "view_image", "cd", "fscore")}
                         for r in ours]).summary()
    s_theirs = EvalReport(theirs).summary()
    key = lambda r: (r["category"], r["model"], r["view_partial"])  # noqa: E731
    by_key = {key(r): r for r in theirs}
    # Per pair relative to max(1, |theirs|): a CD of 50 holds float32 rounding of ~1e-5 relative.
    pair_cd = max(abs(r["cd"] - by_key[key(r)]["cd"]) / max(1.0, abs(by_key[key(r)]["cd"])) for r in ours)
    pair_f = max(abs(r["fscore"] - by_key[key(r)]["fscore"]) for r in ours)
    print(f"torch {torch.__version__}; {len(ours)} pairs, views {args.views}; xmfnet eval scored against "
          f"{meta['gt_selection']}")
    print("\n".join(table("\nxmfnet eval", s_ours)))
    print("\n".join(table("\ntheirs (eval.py's steps)", s_theirs)))
    diffs = {"mean over categories": (s_ours["mean"], s_theirs["mean"]),
             "mean over samples": (s_ours["overall"], s_theirs["overall"])}
    print("\n| difference (ours - theirs) | CD x1e3 | F-score |\n|---|---:|---:|")
    for name, (a, b) in diffs.items():
        print(f"| {name} | {a['cd'] - b['cd']:+.2e} | {a['fscore'] - b['fscore']:+.2e} |")
    print(f"| largest per pair (CD relative to max(1, CD), F absolute) | {pair_cd:.2e} | {pair_f:.2e} |")
    worst = max([pair_cd, pair_f] + [abs(a[m] - b[m]) for a, b in diffs.values() for m in ("cd", "fscore")])
    if worst > args.tolerance:
        print(f"FAIL: differences up to {worst:.2e} > {args.tolerance}")
        return 1
    print(f"OK: equal within {args.tolerance}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
