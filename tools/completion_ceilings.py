"""How far a completion can get on a dataset without a network: what the partials can cover, and
how close the nearest training shape comes to each test shape (CD x10^3 and F-score@0.001 as
``xmfnet eval`` computes them, means over categories).

Usage: python tools/completion_ceilings.py --data TREE [--points 512] [--seed 0]

TREE is a ShapeNet-ViPC-layout tree with train_list.txt / test_list.txt (``vipc generate``).
Every cloud is moved into the object's world frame (the metrics do not change under a rotation;
across objects only the world frame is shared). Rows, over the test split's (object, view) pairs:

* partial, as stored: the view's partial with all its stored points, brought to the scored GT's
  count (FPS from index 0, or tiled), scored as the completion (the first baseline row of every
  ``xmfnet eval`` table);
* partial, network input: ``--points`` random points of it tiled the same way (the second row);
* retrieval: the training GT of the same category nearest to that partial (mean squared
  partial -> GT distance), alone and as the partial's points plus the farthest points of it;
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


def ceilings(tree: Path, points: int, seed: int) -> dict[str, dict[str, list[tuple[float, float]]]]:
    """row -> category -> [(CD, F)] (coverage rows: (share, share))."""
    rng = np.random.default_rng(seed)
    # The training GTs, each normalised by itself as the loader does: in the world frame, and
    # in each of its views' frames (what the network is trained on)
    train: dict[str, list[torch.Tensor]] = defaultdict(list)
    seen: dict[str, list[torch.Tensor]] = defaultdict(list)
    for key in sorted({k for k, _ in layout.read_list(tree / "train_list.txt")}, key=str):
        gt, _, rots = world_clouds(tree, key)
        world = normalised(gt, gt)
        train[key.synset].append(world)
        seen[key.synset] += [world @ torch.from_numpy(r.T).float() for r in rots]
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for key in sorted({k for k, _ in layout.read_list(tree / "test_list.txt")}, key=str):
        gt, parts, rots = world_clouds(tree, key)
        target = protocol_gt(normalised(gt, gt))  # normalised with every stored point, as the loaders
        bank = torch.cat(train[key.synset])  # (T, M, 3)
        views_bank = torch.cat(seen[key.synset])  # (T x V, M, 3)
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
                # camera frame: the pair's view frame, which the network sees (a rotation of the
                # world frame the same for the partial and the GT)
                p, t = (part, target) if frame is None else (part @ frame, target @ frame)
                nearest = shapes[int(nearest_neighbours(p.expand(len(shapes), -1, -1), shapes).dist_xy.mean(1).argmin())][None]
                extra = sample_farthest_points(nearest, t.shape[1] - points)[0]
                preds += [(f"retrieval, {name}", nearest, t), (f"retrieval + partial, {name}", torch.cat([p, extra], 1), t)]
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
    ap.add_argument("--points", type=int, default=512, help="input points per partial (the network's)")
    ap.add_argument("--seed", type=int, default=0, help="for the partials' random subsets")
    args = ap.parse_args()
    for name in ("train_list.txt", "test_list.txt"):
        if not (args.data / name).is_file():
            ap.error(f"{args.data / name} not found: --data takes a tree written by vipc generate")
    rows = ceilings(args.data, args.points, args.seed)
    print(f"| row | CD x1e3 | F-score@{FSCORE_THRESHOLD:g} |\n|---|---:|---:|")
    for name, per_cat in rows.items():
        if name.startswith("coverage"):
            print(f"| {name} (share of GT points) | | {category_mean(per_cat, 0):.3f} |")
        else:
            print(f"| {name} | {category_mean(per_cat, 0):.3f} | {category_mean(per_cat, 1):.3f} |")


if __name__ == "__main__":
    main()
