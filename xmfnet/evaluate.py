"""Evaluation: per-sample metrics, per-category / per-view summaries, Markdown + JSON reports.

The numbers follow ``xmfnet.metrics`` (CD x 10^3 on squared distances, F-score@0.001) against
the protocol's GT (:func:`protocol_gt`: a stored GT of more than 2,048 points, such as the
public release's 3,500, is reduced to 2,048 by farthest point sampling from index 0, as the
authors' evaluation does; ``gt="stored"`` scores against every stored point instead).
The headline "mean" is the mean over categories of the per-category means, which is
how ViPC / XMFnet tables are averaged; the mean over all samples is reported too.
Results do not depend on batch order: samples are sorted before aggregation and the
model runs in eval mode with deterministic FPS.

Two do-nothing rows make a table honest: the stored partial (every stored point, brought to
the completion's count: ``partial_stored`` of ``vipcdata.pairs``, or :func:`partial_baseline`)
scored as the completion, the partial as a user has it; and the network's own input (the
pairing's resampled partial) scored the same way, which a preset with a small input
(``small-2048``: 512 points) under-reports.
"""

from __future__ import annotations

import dataclasses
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

from .config import default_of, knob
from .metrics import FSCORE_THRESHOLD, PROTOCOL_POINTS, completion_metrics
from .ops import sample_farthest_points
from .refine import RefineSpec

# What the completion is scored against: the protocol's GT (protocol_gt) or every stored point.
GT_CHOICES = ("protocol", "stored")


@dataclass(frozen=True)
class EvalSpec:
    """How ``xmfnet eval`` scores (the data: ``xmfnet.run.DataSpec``)."""

    split: str = knob("test", "The split scored.")
    batch_size: int = knob(32, "Pairs per batch.")
    seed: int = knob(0, "View pairing seed (fixed: the table is deterministic).")
    gt: str = knob("protocol", "Score against the protocol's GT (a stored GT of more than 2,048 "
                   "points, as the release's 3,500, reduced to 2,048 by FPS from index 0, as the "
                   "authors' evaluation does) or against the GT as stored (every point).", GT_CHOICES)


def _mean(values: Iterable[float]) -> float:
    values = list(values)
    return math.fsum(values) / len(values) if values else float("nan")


SCORES = ("cd", "fscore", "precision", "recall")


def _scores(rows: list[dict[str, Any]], prefix: str = "") -> dict[str, float]:
    """Means of the scores of ``rows`` (keys ``prefix + score``): CD and F-score, and the F-score's
    precision and recall where every row has them (reports written before they were kept lack them)."""
    return {k: _mean(r[prefix + k] for r in rows) for k in SCORES
            if k in ("cd", "fscore") or all(prefix + k in r for r in rows)}


@dataclass
class EvalReport:
    """Per-sample results; summaries are computed on demand.

    samples: one dict per evaluated pair with keys category, model, view_partial,
        view_image, cd (x 10^3), fscore, precision, recall (the F-score's: the fractions of
        completion points near the GT and of GT points near the completion), gt_points (scored),
        gt_stored_points; with the baselines also baseline_cd / _fscore / _precision / _recall (the
        stored partial), baseline_points (its stored count) and the same input_* keys (the
        network's input), input_points.
    gt: "protocol" or "stored", how the GT was chosen (:func:`protocol_gt`).
    refine: the :class:`xmfnet.refine.RefineSpec` applied to the completions, as a dict; None
        when they were scored as the network gave them.
    """

    samples: list[dict[str, Any]] = field(default_factory=list)
    threshold: float = FSCORE_THRESHOLD
    gt: str = "protocol"
    refine: dict[str, Any] | None = None

    def sorted_samples(self) -> list[dict[str, Any]]:
        return sorted(self.samples, key=lambda s: (s["category"], s["model"], s["view_partial"], s["view_image"]))

    def summary(self) -> dict[str, Any]:
        """Aggregates as plain JSON-able data.

        Returns a dict with
            "per_category": {synset: {"name", "n", "cd", "fscore", "precision", "recall"}},
            "mean": {"cd", "fscore", "precision", "recall"} over categories, "overall": the same
                and "n" over samples (precision and recall where the samples have them),
            "per_view": {synset: {"views": {view: {"n", "cd", "fscore"}}, "mean_cd",
                "best_view", "best_cd", "worst_view", "worst_cd"}} grouped by the partial's view
                index (mean_cd: mean over views of the per-view means),
            "baseline" (the stored partial as completion) and "input_baseline" (the network's
                input as completion): {"per_category": {synset: scores}, "mean" (the scores over
                categories), "points": stored / input point counts seen
                (sorted)}; per_category empty and mean None when not scored,
            "gt": "protocol" | "stored", "gt_points" and "gt_stored_points": the GT point
                counts scored and stored (sorted lists), "gt_selection": in words,
            "refine": the refinement applied (``EvalReport.refine``), "threshold".
        """
        samples = self.sorted_samples()
        by_cat: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for s in samples:
            by_cat[s["category"]].append(s)
        per_category, per_view = {}, {}
        for cat, rows in by_cat.items():
            per_category[cat] = {"name": CATEGORY_NAMES.get(cat, cat), "n": len(rows), **_scores(rows)}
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
        def row(prefix: str) -> dict[str, Any]:
            cats = {cat: _scores(rows, f"{prefix}_")
                    for cat, rows in by_cat.items() if all(f"{prefix}_cd" in r for r in rows)}
            return {"per_category": cats,
                    "mean": _scores(list(cats.values())) if cats else None,
                    "points": sorted({int(r[f"{prefix}_points"]) for r in samples if f"{prefix}_points" in r})}

        gt_points = sorted({int(s["gt_points"]) for s in samples if "gt_points" in s})
        stored = sorted({int(s["gt_stored_points"]) for s in samples if "gt_stored_points" in s})
        return {
            "per_category": per_category,
            "mean": _scores(list(per_category.values())),
            "baseline": row("baseline"),
            "input_baseline": row("input"),
            "overall": {"n": len(samples), **_scores(samples)},
            "per_view": per_view,
            "gt": self.gt,
            "gt_points": gt_points,
            "gt_stored_points": stored,
            "gt_selection": gt_selection(self.gt, stored),
            "refine": self.refine,
            "threshold": self.threshold,
        }

    def to_markdown(self) -> str:
        """A line saying what the completions were scored against, then a table per category
        (CD x 10^3, F-score and its precision and recall, best / worst view), the means and the
        do-nothing rows."""
        s = self.summary()

        def pr(m: dict[str, float]) -> str:
            return " | ".join(f"{m[k]:.3f}" if k in m else "" for k in ("precision", "recall"))

        def scores(m: dict[str, float]) -> str:
            return f"{m['cd']:.3f} | {m['fscore']:.3f} | {pr(m)}"

        lines = [f"Scored against {s['gt_selection']}; CD x 10^3 on squared distances, F-score with "
                 f"the threshold {self.threshold:g} on squared distances (precision: the fraction "
                 f"of completion points within it of the GT; recall: of GT points within it of "
                 f"the completion).", "",
                 *([f"The completions are refined (post-processing, not the network): points within "
                    f"{self.refine['snap']:g} of the network's input moved onto it by "
                    f"{self.refine['method']} (k = {self.refine['neighbours']}).", ""] if self.refine else []),
                 f"| category | synset | n | CD x1e3 | F-score@{self.threshold:g} | precision | recall | "
                 f"best view (CD) | worst view (CD) |",
                 "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
        for cat, m in s["per_category"].items():
            v = s["per_view"][cat]
            lines.append(f"| {m['name']} | {cat} | {m['n']} | {scores(m)} | "
                         f"{v['best_view']:02d} ({v['best_cd']:.3f}) | {v['worst_view']:02d} ({v['worst_cd']:.3f}) |")
        mean = s["mean"]
        lines.append(f"| **mean (over categories)** | | {s['overall']['n']} | **{mean['cd']:.3f}** | "
                     f"**{mean['fscore']:.3f}** | {pr(mean)} | | |")
        lines.append(f"| mean (over samples) | | {s['overall']['n']} | {scores(s['overall'])} | | |")
        for key, name in (("baseline", BASELINE_ROW), ("input_baseline", INPUT_ROW)):
            if s[key]["per_category"]:
                lines.append(f"| {name} ({_counts(s[key]['points'])} points; mean over categories) | | "
                             f"{s['overall']['n']} | {scores(s[key]['mean'])} | | |")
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


BASELINE_ROW = "baseline: the stored partial as completion"
INPUT_ROW = "baseline: the network's input as completion"


def _counts(points: list[int]) -> str:
    if not points:
        return "?"
    return f"{points[0]:,}" if len(points) == 1 else f"{points[0]:,}-{points[-1]:,}"


def gt_selection(gt: str, stored: list[int], points: int = PROTOCOL_POINTS) -> str:
    """In words, which GT points a report scored against (``stored``: the stored counts)."""
    if gt == "stored":
        return f"the GT as stored ({_counts(stored)} points)"
    if stored and stored[-1] > points:
        return (f"the protocol's GT: {points:,} points by farthest point sampling from index 0 of the "
                f"stored {_counts(stored)}")
    return f"the protocol's GT: the stored {_counts(stored)} points (at most {points:,}: kept as stored)"


def protocol_gt(gt: torch.Tensor, points: int = PROTOCOL_POINTS) -> torch.Tensor:
    """The GT that the protocol scores against: a stored GT of more than ``points`` points
    reduced by farthest point sampling from index 0 (the authors' evaluation: FPS of the
    release's 3,500-point GT to 2,048, after normalising with all of them); smaller GTs as
    they are. A denser GT puts a GT point nearer to every predicted one, so scoring all the
    stored points would raise the F-score above the published protocol's.

    Args:
        gt: (B, M, 3) float, normalised; points: the protocol's count.
    Returns:
        (B, min(M, points), 3) float (``gt`` itself when M <= points).
    """
    return sample_farthest_points(gt, points)[0] if gt.shape[1] > points else gt


def partial_baseline(partial: torch.Tensor, points: int) -> torch.Tensor:
    """The do-nothing completion: the partial itself at the evaluated point count, by farthest
    point sampling from index 0 when it has more points, tiled when it has fewer (every point
    kept, multiplicities within one of each other: the rule of ``partial_stored``,
    :func:`vipcdata.streaming.pairs.stored_partial_indices`).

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
    gt: str = default_of(EvalSpec, "gt"),
    refine: RefineSpec = RefineSpec(),
) -> EvalReport:
    """Run ``model`` over batches (the training batch contract) and score against "gt".

    Args:
        model: an :class:`xmfnet.nn.XMFnet` (or DDP-unwrapped equivalent); put in eval
            mode for the call and restored afterwards.
        data: iterable of batch dicts with "partial", "image", "gt", "category", "model",
            "view_partial", "view_image", optionally "partial_stored" (B, K, 3) (the stored
            partial, ``PairConfig.stored_partial_points``).
        device: where to run (default: the model's device).
        threshold: F-score threshold on squared distance.
        baseline: also score the do-nothing completions, each brought to the completion's
            count: the stored partial ("partial_stored"; ``baseline_*`` per sample, only for
            batches that carry it) and the network's input ("partial", FPS-reduced from index 0
            to the model's ``num_points`` when longer, as the network does; ``input_*``).
        gt: "protocol" (:func:`protocol_gt`) or "stored" (every stored GT point).
        refine: applied to each completion, with the network's input partial ("partial"), before
            it is scored (:mod:`xmfnet.refine`; off by default: the network's output as it is).

    Returns:
        :class:`EvalReport`.
    """
    if gt not in GT_CHOICES:
        raise ValueError(f"gt must be one of {GT_CHOICES}, got {gt!r}")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval()
    unimodal = getattr(getattr(model, "config", None), "unimodal", False)
    report = EvalReport(threshold=threshold, gt=gt,
                        refine=dataclasses.asdict(refine) if refine.snap > 0 else None)
    try:
        for batch in tqdm(data, desc="eval", disable=not progress, leave=False):
            image = None if unimodal else batch["image"].to(device)
            partial, stored_gt = batch["partial"].to(device), batch["gt"].to(device)
            target = protocol_gt(stored_gt) if gt == "protocol" else stored_gt
            pred = refine.apply(partial, model(partial, image))
            m = completion_metrics(pred, target, threshold)
            extra: dict[str, list] = {k: m[k].cpu().tolist() for k in SCORES}
            if baseline:
                # What the network reads: it FPS-reduces a longer partial (the reference pairing's
                # 3,500 padded points) to its num_points from index 0.
                width = getattr(getattr(model, "config", None), "num_points", partial.shape[1])
                seen = sample_farthest_points(partial, width)[0] if partial.shape[1] > width else partial
                rows = [("input", seen, seen.shape[1])]
                if batch.get("partial_stored") is not None:
                    counts = batch.get("partial_stored_points")
                    rows.insert(0, ("baseline", batch["partial_stored"].to(device), counts))
                scored: list[tuple[torch.Tensor, dict]] = []
                for prefix, cloud, count in rows:
                    # the network's input is often the stored partial itself (2,048 points in):
                    # the same cloud, the same scores, one nearest-neighbour sweep
                    b = next((m for c, m in scored if c.shape == cloud.shape and torch.equal(c, cloud)), None)
                    if b is None:
                        b = completion_metrics(partial_baseline(cloud, pred.shape[1]), target, threshold)
                        scored.append((cloud, b))
                    extra.update({f"{prefix}_{k}": b[k].cpu().tolist() for k in SCORES})
                    extra[f"{prefix}_points"] = (count.tolist() if isinstance(count, torch.Tensor)
                                                 else [count if count is not None else cloud.shape[1]] * len(pred))
            # one read of each per-sample tensor per batch, not one sync per sample
            views_p, views_i = (torch.as_tensor(batch[k]).tolist() for k in ("view_partial", "view_image"))
            for i in range(len(pred)):
                row = {"category": str(batch["category"][i]), "model": str(batch["model"][i]),
                       "view_partial": int(views_p[i]), "view_image": int(views_i[i]),
                       "gt_points": int(target.shape[1]), "gt_stored_points": int(stored_gt.shape[1])}
                row.update({k: v[i] for k, v in extra.items()})
                report.samples.append(row)
    finally:
        model.train(was_training)
    return report


def default_eval_dir(checkpoint: str, split: str) -> Path:
    """Where `xmfnet eval` writes without --out (``checkpoint``: a file or a bundled model's
    name): the run folder of a checkpoint that sits in <run>/checkpoints/ (a training run's
    layout), else a folder beside the checkpoint named after it, so a loose file never sends the
    results outside its own folder; for a bundled model's name, eval-<name>-<split> in the
    working folder."""
    if not Path(checkpoint).exists():
        return Path(f"eval-{checkpoint}-{split}")
    checkpoint = Path(checkpoint).resolve()
    if checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / f"eval-{split}"
    return checkpoint.parent / f"{checkpoint.stem}-eval-{split}"
