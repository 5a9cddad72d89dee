"""Evaluation: per-sample metrics, per-category / per-view summaries, Markdown + JSON reports.

The numbers follow ``xmfnet.metrics`` (CD x 10^3 on squared distances, F-score@0.001).
The headline "mean" is the mean over categories of the per-category means, which is
how ViPC / XMFnet tables are averaged; the mean over all samples is reported too.
Results do not depend on batch order: samples are sorted before aggregation and the
model runs in eval mode with deterministic FPS.
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from vipcdata.layout import CATEGORY_NAMES

from .metrics import FSCORE_THRESHOLD, completion_metrics
from .ops import sample_farthest_points



def _mean(values: Iterable[float]) -> float:
    values = list(values)
    return math.fsum(values) / len(values) if values else float("nan")


@dataclass
class EvalReport:
    """Per-sample results; summaries are computed on demand.

    samples: one dict per evaluated pair with keys category, model, view_partial,
        view_image, cd (x 10^3), fscore.
    """

    samples: list[dict[str, Any]] = field(default_factory=list)
    threshold: float = FSCORE_THRESHOLD

    def sorted_samples(self) -> list[dict[str, Any]]:
        return sorted(self.samples, key=lambda s: (s["category"], s["model"], s["view_partial"], s["view_image"]))

    def summary(self) -> dict[str, Any]:
        """Aggregates as plain JSON-able data.

        Returns a dict with
            "per_category": {synset: {"name", "n", "cd", "fscore"}},
            "mean": {"cd", "fscore"} over categories, "overall": {"cd", "fscore", "n"} over samples,
            "per_view": {synset: {"views": {view: {"n", "cd", "fscore"}}, "mean_cd",
                "best_view", "best_cd", "worst_view", "worst_cd"}} grouped by the partial's view
                index (mean_cd: mean over views of the per-view means),
            "threshold".
        """
        samples = self.sorted_samples()
        by_cat: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for s in samples:
            by_cat[s["category"]].append(s)
        per_category, per_view = {}, {}
        for cat, rows in by_cat.items():
            per_category[cat] = {"name": CATEGORY_NAMES.get(cat, cat), "n": len(rows),
                                 "cd": _mean(r["cd"] for r in rows), "fscore": _mean(r["fscore"] for r in rows)}
            views: dict[int, list[dict[str, Any]]] = defaultdict(list)
            for r in rows:
                views[int(r["view_partial"])].append(r)
            table = {v: {"n": len(vr), "cd": _mean(r["cd"] for r in vr), "fscore": _mean(r["fscore"] for r in vr)}
                     for v, vr in sorted(views.items())}
            best = min(table, key=lambda v: (table[v]["cd"], v))
            worst = max(table, key=lambda v: (table[v]["cd"], -v))
            per_view[cat] = {"views": {str(v): m for v, m in table.items()},
                             "mean_cd": _mean(m["cd"] for m in table.values()),
                             "best_view": best, "best_cd": table[best]["cd"],
                             "worst_view": worst, "worst_cd": table[worst]["cd"]}
        baseline = {cat: {"cd": _mean(r["baseline_cd"] for r in rows), "fscore": _mean(r["baseline_fscore"] for r in rows)}
                    for cat, rows in by_cat.items() if all("baseline_cd" in r for r in rows)}
        return {
            "per_category": per_category,
            "mean": {"cd": _mean(c["cd"] for c in per_category.values()),
                     "fscore": _mean(c["fscore"] for c in per_category.values())},
            "baseline": {"per_category": baseline,
                         "mean": {"cd": _mean(c["cd"] for c in baseline.values()),
                                  "fscore": _mean(c["fscore"] for c in baseline.values())}},
            "overall": {"n": len(samples), "cd": _mean(s["cd"] for s in samples),
                        "fscore": _mean(s["fscore"] for s in samples)},
            "per_view": per_view,
            "threshold": self.threshold,
        }

    def to_markdown(self) -> str:
        """Table per category (CD x 10^3, F-score, best / worst view) plus the means."""
        s = self.summary()
        lines = [f"| category | synset | n | CD x1e3 | F-score@{self.threshold:g} | best view (CD) | worst view (CD) |",
                 "|---|---|---:|---:|---:|---:|---:|"]
        for cat, m in s["per_category"].items():
            v = s["per_view"][cat]
            lines.append(f"| {m['name']} | {cat} | {m['n']} | {m['cd']:.3f} | {m['fscore']:.3f} | "
                         f"{v['best_view']:02d} ({v['best_cd']:.3f}) | {v['worst_view']:02d} ({v['worst_cd']:.3f}) |")
        lines.append(f"| **mean (over categories)** | | {s['overall']['n']} | **{s['mean']['cd']:.3f}** | "
                     f"**{s['mean']['fscore']:.3f}** | | |")
        lines.append(f"| mean (over samples) | | {s['overall']['n']} | {s['overall']['cd']:.3f} | "
                     f"{s['overall']['fscore']:.3f} | | |")
        if s["baseline"]["per_category"]:
            b = s["baseline"]["mean"]
            lines.append(f"| baseline: the partial as completion (mean over categories) | | {s['overall']['n']} | "
                         f"{b['cd']:.3f} | {b['fscore']:.3f} | | |")
        return "\n".join(lines) + "\n"

    def save(self, out_dir: str | os.PathLike) -> dict[str, Path]:
        """Write ``metrics.json`` (summary), ``metrics.md`` (table), ``samples.jsonl`` (per sample)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"json": out / "metrics.json", "markdown": out / "metrics.md", "samples": out / "samples.jsonl"}
        paths["json"].write_text(json.dumps(self.summary(), indent=2, sort_keys=True) + "\n")
        paths["markdown"].write_text(self.to_markdown())
        paths["samples"].write_text("".join(json.dumps(r, sort_keys=True) + "\n" for r in self.sorted_samples()))
        return paths


def partial_baseline(partial: torch.Tensor, points: int) -> torch.Tensor:
    """The do-nothing completion: the partial itself at the evaluated point count, by farthest
    point sampling from index 0 when it has more points, tiled when it has fewer.

    Args:
        partial: (B, N, 3) float; points: the completion's size.
    Returns:
        (B, points, 3) float.
    """
    n = partial.shape[1]
    if n > points:
        return sample_farthest_points(partial, points)[0]
    return partial.repeat(1, -(-points // n), 1)[:, :points] if n < points else partial


@torch.no_grad()
def evaluate_model(
    model: torch.nn.Module,
    data: Iterable[dict[str, Any]],
    device: str | torch.device | None = None,
    threshold: float = FSCORE_THRESHOLD,
    progress: bool = False,
    baseline: bool = True,
) -> EvalReport:
    """Run ``model`` over batches (the training batch contract) and score against "gt".

    Args:
        model: an :class:`xmfnet.nn.XMFnet` (or DDP-unwrapped equivalent); put in eval
            mode for the call and restored afterwards.
        data: iterable of batch dicts with "partial", "image", "gt", "category", "model",
            "view_partial", "view_image".
        device: where to run (default: the model's device).
        threshold: F-score threshold on squared distance.
        baseline: also score the partial as the completion (``baseline_*`` per sample).

    Returns:
        :class:`EvalReport`.
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    unimodal = getattr(getattr(model, "config", None), "unimodal", False)
    report = EvalReport(threshold=threshold)
    try:
        for batch in tqdm(data, desc="eval", disable=not progress, leave=False):
            image = None if unimodal else batch["image"].to(device)
            partial, gt = batch["partial"].to(device), batch["gt"].to(device)
            pred = model(partial, image)
            m = completion_metrics(pred, gt, threshold)
            cd, fs = m["cd"].cpu().tolist(), m["fscore"].cpu().tolist()
            if baseline:
                base = completion_metrics(partial_baseline(partial, pred.shape[1]), gt, threshold)
                bcd, bfs = base["cd"].cpu().tolist(), base["fscore"].cpu().tolist()
            # one read of each per-sample tensor per batch, not one sync per sample
            views_p, views_i = (torch.as_tensor(batch[k]).tolist() for k in ("view_partial", "view_image"))
            for i in range(len(cd)):
                row = {"category": str(batch["category"][i]), "model": str(batch["model"][i]),
                       "view_partial": int(views_p[i]), "view_image": int(views_i[i]),
                       "cd": cd[i], "fscore": fs[i]}
                if baseline:
                    row.update(baseline_cd=bcd[i], baseline_fscore=bfs[i])
                report.samples.append(row)
    finally:
        model.train(was_training)
    return report
