"""How far a completion can get on a dataset without a network: what the partials can cover, and
how close the nearest training shape comes to each test shape (CD x10^3 and F-score@0.001 as
``xmfnet eval`` computes them, means over categories).

Usage: python tools/studies/completion_ceilings.py --data TREE [--train-data TREE2] [--points 512]
       [--frames world,camera] [--seed 0]

TREE is a ShapeNet-ViPC-layout tree with train_list.txt / test_list.txt (``vipc generate``); its
test split is scored. The training shapes are TREE's train split, or with ``--train-data`` every
object of TREE2 (a pretraining tree, whose objects are all in its train list).
Every cloud is moved into the object's world frame (the metrics do not change under a rotation;
across objects only the world frame is shared). Rows, over the test split's (object, view) pairs:

* partial, as stored: the view's partial with all its stored points, brought to the scored GT's
  count (FPS from index 0, or tiled), scored as the completion (the first baseline row of every
  ``xmfnet eval`` table);
* partial, network input: ``--points`` random points of it tiled the same way (the second row);
* retrieval, in each of ``--frames``: the training GT of the same category nearest to that
  partial (mean squared partial -> GT distance), alone and, when ``--points`` is below the GT's
  count, as the partial's points plus the farthest points of it (the camera frame compares every
  pair with every training view: the costly row);
* oracle: per test object, the training GT of its category with the best F-score against the
  object's own GT (what recalling a training shape could score at best);
* coverage: the share of GT points within the F-score's radius of one view's stored partial,
  and of every view's partial together (what any view shows of the object).
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from vipcdata import layout
from vipcdata.cameras import reference_rotation
from xmfnet.evaluate import partial_baseline, protocol_gt
from xmfnet.metrics import FSCORE_THRESHOLD, completion_metrics
from xmfnet.ops import nearest_neighbours, sample_farthest_points


def world_clouds(tree: Path, key) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """(GT (M, 3), [partial (N_v, 3) per view], [world -> view rotation (3, 3) per view]) of one
    object, float64, the clouds in its world frame."""
    meta = layout.read_rendering_metadata(layout.rendering_dir(tree, key) / "rendering_metadata.txt")
    # a view's clouds are p_world @ R_v.T, so p_world = p_view @ R_v
    rots = [reference_rotation(az, el) for az, el, *_ in meta]
    gt = layout.read_dat(layout.gt_path(tree, key, 0)).astype(np.float64) @ rots[0]
    parts = [layout.read_dat(layout.partial_path(tree, key, v)).astype(np.float64) @ r for v, r in enumerate(rots)]
    return gt, parts, rots


def normalised(cloud: np.ndarray, gt: np.ndarray) -> torch.Tensor:
    """(1, N, 3) float32: ``cloud`` in the unit-sphere frame of ``gt`` (the loaders')."""
    centre = gt.mean(0)
    return torch.from_numpy((cloud - centre) / np.linalg.norm(gt - centre, axis=1).max()).float()[None]


def ceilings(tree: Path, points: int, seed: int, train_tree: Path | None = None,
             frames: tuple[str, ...] = ("world", "camera")) -> dict[str, dict[str, list[tuple[float, float]]]]:
    """row -> category -> [(CD, F)] (coverage rows: (share, share)); the training shapes are
    ``train_tree``'s train split when given, else ``tree``'s."""
    rng = np.random.default_rng(seed)
    # The training GTs, each normalised by itself as the loader does: in the world frame, and
    # in each of its views' frames (what the network is trained on)
    train: dict[str, list[torch.Tensor]] = defaultdict(list)
    seen: dict[str, list[torch.Tensor]] = defaultdict(list)
    source = train_tree or tree
    for key in sorted({k for k, _ in layout.read_list(source / "train_list.txt")}, key=str):
        gt, _, rots = world_clouds(source, key)
        world = normalised(gt, gt)
        train[key.synset].append(world)
        if "camera" in frames:
            seen[key.synset] += [world @ torch.from_numpy(r.T).float() for r in rots]
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for key in sorted({k for k, _ in layout.read_list(tree / "test_list.txt")}, key=str):
        gt, parts, rots = world_clouds(tree, key)
        target = protocol_gt(normalised(gt, gt))  # normalised with every stored point, as the loaders
        bank = torch.cat(train[key.synset])  # (T, M, 3)
        views_bank = torch.cat(seen[key.synset]) if "camera" in frames else None  # (T x V, M, 3)
        scores = completion_metrics(bank, target.expand(len(bank), -1, -1))
        best = int(scores["fscore"].argmax())
        rows["oracle: best training shape"][key.synset].append((scores["cd"][best].item(),
                                                                 scores["fscore"][best].item()))
        for view, rot in zip(parts, rots):
            part = normalised(view[rng.choice(len(view), points, replace=len(view) < points)], gt)
            to_view = torch.from_numpy(rot.T).float()
            preds = [("partial, as stored", partial_baseline(normalised(view, gt), target.shape[1]), target),
                     ("partial, network input", partial_baseline(part, target.shape[1]), target)]
            for name, frame, shapes in (("world frame", None, bank), ("camera frame", to_view, views_bank)):
                if name.split()[0] not in frames:
                    continue
                # camera frame: the pair's view frame, which the network sees (a rotation of the
                # world frame the same for the partial and the GT)
                p, t = (part, target) if frame is None else (part @ frame, target @ frame)
                nearest = shapes[int(nearest_neighbours(p.expand(len(shapes), -1, -1), shapes).dist_xy.mean(1).argmin())][None]
                preds.append((f"retrieval, {name}", nearest, t))
                if points < t.shape[1]:  # with as many points as the GT the partial leaves no room
                    extra = sample_farthest_points(nearest, t.shape[1] - points)[0]
                    preds.append((f"retrieval + partial, {name}", torch.cat([p, extra], 1), t))
            for name, pred, t in preds:
                m = completion_metrics(pred, t)
                rows[name][key.synset].append((m["cd"].item(), m["fscore"].item()))

        def covered(cloud: np.ndarray) -> float:
            d = nearest_neighbours(target, normalised(cloud, gt)).dist_xy
            return (d < FSCORE_THRESHOLD).float().mean().item()

        one = float(np.mean([covered(p) for p in parts]))
        every = covered(np.concatenate(parts))
        rows["coverage: one view's stored partial"][key.synset].append((one, one))
        rows["coverage: every view's partial together"][key.synset].append((every, every))
    return rows


def category_mean(per_cat: dict[str, list], column: int) -> float:
    return math.fsum(np.mean([x[column] for x in v]) for v in per_cat.values()) / len(per_cat)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="a ShapeNet-ViPC-layout tree with its lists")
    ap.add_argument("--train-data", type=Path, help="take the training shapes from this tree's train split")
    ap.add_argument("--points", type=int, default=512, help="input points per partial (the network's)")
    ap.add_argument("--frames", default="world,camera", help="retrieval frames: world, camera or both")
    ap.add_argument("--seed", type=int, default=0, help="for the partials' random subsets")
    args = ap.parse_args()
    for tree, name in ((args.data, "train_list.txt"), (args.data, "test_list.txt"), (args.train_data, "train_list.txt")):
        if tree is not None and not (tree / name).is_file():
            ap.error(f"{tree / name} not found: --data and --train-data take trees written by vipc generate")
    frames = tuple(f.strip() for f in args.frames.split(",") if f.strip())
    if not frames or set(frames) - {"world", "camera"}:
        ap.error(f"--frames {args.frames!r}: give world, camera or world,camera")
    rows = ceilings(args.data, args.points, args.seed, args.train_data, frames)
    print(f"| row | CD x1e3 | F-score@{FSCORE_THRESHOLD:g} |\n|---|---:|---:|")
    for name, per_cat in rows.items():
        if name.startswith("coverage"):
            print(f"| {name} (share of GT points) | | {category_mean(per_cat, 0):.3f} |")
        else:
            print(f"| {name} | {category_mean(per_cat, 0):.3f} | {category_mean(per_cat, 1):.3f} |")


if __name__ == "__main__":
    main()
