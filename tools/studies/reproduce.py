"""The paper's ablations in one command: data, every run (3 seeds each), tables and figures.

    python tools/studies/reproduce.py --out runs/study-cpu                        # CPU scale, procedural data
    python tools/studies/reproduce.py --out /tmp/quick --quick                   # the same in about a minute
    python tools/studies/reproduce.py --out runs/study-paper --scale paper --device cuda \\
        --shards /data/vipc-shards                                       # the public release, a GPU
    python tools/studies/reproduce.py --out /tmp/dry --scale paper --shards /data/vipc-shards \\
        --max-steps 2 --batch-size 2 --seeds 0                           # the same path, 2 steps a run

Without ``--shards`` the bundled procedural shapes are generated and sharded into OUT/data and
OUT/shards (``vipc generate`` / ``vipc shard``); with it, any folder holding ``train.json`` and
``test.json`` from ``vipc shard`` is used (the public release packed by ``vipc shard --src
ShapeNetViPC-Dataset``). Every run has its own folder OUT/runs/<ablation>/seed<k>[/<category>]
with the trainer's checkpoints and metrics, the evaluation (``xmfnet eval``'s protocol) and a
``result.json`` written last: a rerun skips runs that have one, continues a run that has a
checkpoint, and then rewrites the tables (OUT/RESULTS.md, OUT/results.json) and the figures
(OUT/completions.png, OUT/curves.png, OUT/per_view.png) from whatever has finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from tqdm import tqdm

from vipcdata.drawing import draw_points, first_per_category, labelled_cell
from xmfnet.config import RECIPES, XMFnetConfig, get_config
from xmfnet.evaluate import evaluate_model
from xmfnet.inference import load_model
from xmfnet.modes import training_mode
from xmfnet.plot import line_chart
from xmfnet.run import DataSpec, LoopSpec, ModelSpec, RecipeSpec, RunSpec, build, eval_loader

CATEGORIES = ("airplane", "cabinet", "car", "chair", "lamp", "sofa", "table", "watercraft")


# ---------------------------------------------------------------------------- what is run


@dataclass(frozen=True)
class Ablation:
    """One row of the tables: a way to train XMFnet.

    name: folder and key; label: the row's text.
    mode: "supervised" or "weak"; recipe: a key of ``xmfnet.config.RECIPES`` (the paper's
        schedule and losses, or the authors' code's).
    unimodal: drop the image branch. mixup: the weak mode's mixup (off: samples pass unmixed).
    image_step: the weak mode's L_I step (DCD + rendering loss); off: every step is L_PC.
    dcd: the L_I step's point term is DCD (off: the weighted Chamfer of L_PC).
    """

    name: str
    label: str
    mode: str = "supervised"
    recipe: str = "paper"
    unimodal: bool = False
    mixup: bool = True
    image_step: bool = True
    dcd: bool = True


ABLATIONS: tuple[Ablation, ...] = (
    Ablation("sup-multimodal", "supervised, multimodal (XMFnet)"),
    Ablation("sup-unimodal", "supervised, unimodal (no image branch)", unimodal=True),
    Ablation("sup-multimodal-code", "supervised, multimodal, authors' code recipe", recipe="reference-code"),
    Ablation("weak-resample", "weakly supervised: resampling", "weak", mixup=False, image_step=False),
    Ablation("weak-mixup", "weakly supervised: + mixup", "weak", image_step=False),
    Ablation("weak-render", "weakly supervised: + rendering (full)", "weak"),
    Ablation("weak-render-nodcd", "weakly supervised: full, DCD off", "weak", dcd=False),
    Ablation("weak-render-code", "weakly supervised: full, authors' code recipe", "weak", recipe="reference-code"),
)

# The paper's directions, as (better, worse, what the paper reports): CD of ``better`` lower.
DIRECTIONS: tuple[tuple[str, str, str], ...] = (
    ("sup-multimodal", "sup-unimodal", "image branch helps (1.470 vs 1.570, 3 categories)"),
    ("weak-mixup", "weak-resample", "mixup helps (4.239 vs 4.568, airplane)"),
    ("weak-render", "weak-mixup", "rendering loss helps (2.426 vs 4.239, airplane)"),
    ("weak-render", "weak-render-nodcd", "DCD in the L_I step helps"),
    ("sup-multimodal", "weak-render", "full supervision beats weak supervision"),
)

# A direction is called only when the difference is at least this many pooled seed standard
# deviations: a smaller one is within what reseeding the same run moves by.
VERDICT_STD = 2.0


def verdict(difference: float, pooled_std: float, threshold: float = VERDICT_STD) -> str:
    """"holds" when ``difference`` (the other row's CD minus the expected better row's) is at
    least ``threshold`` pooled seed standard deviations, "reversed" when it is at most minus
    that, else "unresolved" (also without a spread to compare with: one seed, or none)."""
    if not pooled_std > 0 or math.isnan(difference):
        return "unresolved"
    z = difference / pooled_std
    return "holds" if z >= threshold else "reversed" if z <= -threshold else "unresolved"


@dataclass(frozen=True)
class Scale:
    """How big the study is.

    objects: procedural objects generated per category (ignored with ``--shards``);
        views: views per object; categories: the categories used.
    preset: the supervised network (``xmfnet.config.PRESETS``); the weak runs use its weak
        preset. supervised_overrides / weak_overrides: ``XMFnetConfig`` fields changed on them.
    epochs: None keeps each recipe's own count, else every run trains this many epochs (the
        recipe's lr milestones move proportionally); lr_factor: every recipe's learning rate
        times this (short runs want a larger step; the recipes keep their ratio).
    batch_size: per step (None: the recipe's). seeds: one run per seed and ablation.
    per_category: one model per category (the paper) instead of one for all categories.
    max_steps: stop every run after this many steps (0: no limit; the quick mode).
    """

    objects: int
    views: int
    categories: tuple[str, ...]
    preset: str
    supervised_overrides: tuple[tuple[str, Any], ...] = ()
    weak_overrides: tuple[tuple[str, Any], ...] = ()
    epochs: int | None = None
    lr_factor: float = 1.0
    batch_size: int | None = None
    seeds: tuple[int, ...] = (0, 1, 2)
    per_category: bool = False
    max_steps: int = 0
    generate_points: int = 2048

    def network(self, ablation: Ablation) -> XMFnetConfig:
        if ablation.mode == "weak":
            return get_config(training_mode(ablation.mode).preset(self.preset), **dict(self.weak_overrides))
        return get_config(self.preset, **dict(self.supervised_overrides))

    def run_spec(self, ablation: Ablation, seed: int, shards: Path, synset: str | None, out: Path,
                 device: str, workers: int) -> RunSpec:
        """The training run of ``ablation`` at ``seed`` on ``shards``' train split (``synset``'s
        pairs only when given), in ``out``."""
        base = RECIPES[ablation.recipe].train_config(ablation.mode)
        epochs = self.epochs or base.epochs
        # Milestones keep their place in the schedule when the epoch count changes.
        milestones = tuple(sorted({max(1, round(m * epochs / base.epochs)) for m in base.milestones
                                   if round(m * epochs / base.epochs) < epochs}))
        options = (() if ablation.image_step else (("weak_steps", "pc"),)) + \
            (() if ablation.dcd else (("image_distance", "wcd"),))
        return RunSpec(
            data=DataSpec(shards=str(shards), categories=(synset,) if synset else (), workers=workers),
            model=ModelSpec(config=self.network(ablation), unimodal=ablation.unimodal),
            recipe=RecipeSpec(mode=ablation.mode, name=ablation.recipe, mixup=ablation.mixup, options=options + (
                ("epochs", epochs), ("milestones", milestones), ("lr", base.lr * self.lr_factor),
                ("batch_size", self.batch_size), ("save_every", 10_000), ("seed", seed))),
            loop=LoopSpec(out=out, max_steps=self.max_steps, device=device, progress=False))


SCALES: dict[str, Scale] = {
    # small-2048: 512 input points, the protocol's 2048 output points.
    "cpu": Scale(objects=16, views=24, categories=CATEGORIES, preset="small-2048",
                 epochs=2, batch_size=16),
    # The paper: its networks, schedules and batch sizes, one model per category.
    "paper": Scale(objects=0, views=24, categories=CATEGORIES, preset="paper", per_category=True),
    # A smoke test of every path (tests/xmfnet/test_reproduce.py): tiny data, a few steps.
    "quick": Scale(objects=3, views=4, categories=("airplane", "chair"), preset="small",
                   supervised_overrides=(("num_points", 128), ("keep_points", 64), ("encoder_points", (64, 16)),
                                         ("decoder_points", 16), ("image_size", 32)),
                   weak_overrides=(("num_points", 128), ("encoder_points", (64, 16)), ("decoder_points", 32),
                                   ("image_size", 32)),
                   epochs=1, batch_size=4, seeds=(0, 1), max_steps=3, generate_points=256),
}


@dataclass(frozen=True)
class Training:
    """One training of the study: an ablation at a seed, on one category or all of them."""

    ablation: Ablation
    seed: int
    category: str | None  # None: all categories in one model

    @property
    def key(self) -> str:
        return f"{self.ablation.name}/seed{self.seed}" + (f"/{self.category}" if self.category else "")


def plan(scale: Scale, only: tuple[str, ...] = ()) -> list[Training]:
    """Every run, seed-major: all ablations at the first seed come before any second seed, so a
    partial study already has one of each."""
    ablations = [a for a in ABLATIONS if not only or a.name in only]
    cats = scale.categories if scale.per_category else (None,)
    return [Training(a, s, c) for s in scale.seeds for a in ablations for c in cats]


# ---------------------------------------------------------------------------- data


def _cli(module: str, *args: str) -> None:
    cmd = [sys.executable, "-m", module, *args]
    print("+", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)


def prepare_data(scale: Scale, out: Path, workers: int) -> Path:
    """Generate and shard the procedural dataset once (both CLIs are resumable)."""
    shards = out / "shards"
    if (shards / "train.json").is_file() and (shards / "test.json").is_file():
        return shards
    spec = ",".join(f"{c}:{scale.objects}" for c in scale.categories)
    _cli("vipcdata.cli", "generate", "--procedural", spec, "--out", str(out / "data"), "--views", str(scale.views),
         "--points", str(scale.generate_points), "--workers", str(workers))
    _cli("vipcdata.cli", "shard", "--src", str(out / "data"), "--out", str(shards), "--workers", str(workers))
    return shards


# ---------------------------------------------------------------------------- one run


def _test_loader(shards: Path, cfg: XMFnetConfig, category: str | None, workers: int, device: str, stored: int):
    """The test split for scoring ``cfg``'s network, batches carrying the stored partial at ``stored``
    points (the evaluation's first baseline row)."""
    data = DataSpec(shards=str(shards), split="test", categories=(category,) if category else (), workers=workers)
    return eval_loader(data, cfg, batch_size=32, device=device, stored_points=stored)


def _category_ids(shards: Path, names: tuple[str, ...]) -> dict[str, str]:
    """name -> the synset id the shards use for it."""
    cats = json.loads((shards / "train.json").read_text())["categories"]
    by_name = {v["name"]: k for k, v in cats.items()}
    return {n: by_name[n] for n in names if n in by_name}


def execute(run: Training, scale: Scale, shards: Path, out: Path, device: str, workers: int) -> dict[str, Any]:
    """Train (or continue) and evaluate one run; its result.json marks it done."""
    folder = out / "runs" / run.key
    result_path = folder / "result.json"
    if result_path.is_file():
        return json.loads(result_path.read_text())
    ab = run.ablation
    synset = _category_ids(shards, (run.category,))[run.category] if run.category else None
    built = build(scale.run_spec(ab, run.seed, shards, synset, folder / "train", device, workers))
    trainer = built.trainer
    net, train_cfg = trainer.model_config, trainer.config
    spent = json.loads((folder / "time.json").read_text())["train_s"] if (folder / "time.json").exists() else 0.0
    t0 = time.perf_counter()
    # One epoch per fit call, so the time spent is on disk with every checkpoint.
    while trainer.epoch < train_cfg.epochs and not (scale.max_steps and trainer.step >= scale.max_steps):
        built.fit(trainer.epoch + 1)
        (folder / "time.json").write_text(json.dumps({"train_s": spent + time.perf_counter() - t0}))
    train_s = spent + time.perf_counter() - t0
    t1 = time.perf_counter()
    test = _test_loader(shards, net, synset, workers, device, stored=net.output_points)
    report = evaluate_model(trainer.model, test, device=device)
    report.save(folder / "eval")
    result = {"run": run.key, "ablation": ab.name, "seed": run.seed, "category": run.category,
              "network": net.to_dict(), "training": train_cfg.to_dict(), "steps": trainer.step,
              "epochs": trainer.epoch, "train_s": train_s, "eval_s": time.perf_counter() - t1,
              "summary": report.summary()}
    tmp = result_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, result_path)
    return result


# ---------------------------------------------------------------------------- tables


def _stats(values: list[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (n - 1; 0 for one value), count."""
    n = len(values)
    if not n:
        return float("nan"), float("nan"), 0
    m = math.fsum(values) / n
    sd = math.sqrt(math.fsum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return m, sd, n


def _pm(stat: tuple[float, float, int], digits: int = 3) -> str:
    m, sd, n = stat
    if not n:
        return "-"
    return f"{m:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{m:.{digits}f}"


BASELINE_LABEL = "partial only: the stored partial (all its points) as the completion"
INPUT_LABEL = "partial only: the network's input as the completion"


def collect(results: list[dict[str, Any]]) -> dict[str, dict[int, dict[str, Any]]]:
    """ablation -> seed -> merged per-category numbers of that (ablation, seed), whether one model
    covered every category or one model per category did."""
    merged: dict[str, dict[int, dict[str, Any]]] = {}
    for r in results:
        slot = merged.setdefault(r["ablation"], {}).setdefault(r["seed"], {"cats": {}, "base": {}, "input": {},
                                                                         "views": {}})
        s = r["summary"]
        for cat, m in s["per_category"].items():
            slot["cats"][cat] = m
            slot["views"][cat] = s["per_view"][cat]
            if cat in s["baseline"]["per_category"]:
                slot["base"][cat] = s["baseline"]["per_category"][cat]
            if cat in s.get("input_baseline", {}).get("per_category", {}):
                slot["input"][cat] = s["input_baseline"]["per_category"][cat]
    return merged


def _seed_values(by_seed: dict[int, dict[str, Any]], cats: list[str], what) -> list[float]:
    """One number per seed that has every category: ``what(slot, cats)``."""
    return [what(slot, cats) for _, slot in sorted(by_seed.items()) if all(c in slot["cats"] for c in cats)]


def _mean_of(key: str):
    return lambda slot, cats: float(np.mean([slot["cats"][c][key] for c in cats]))


def _view_of(key: str):
    return lambda slot, cats: float(np.mean([slot["views"][c][key] for c in cats]))


def tables(results: list[dict[str, Any]], expected: list[Training], seconds: float | None = None) -> tuple[str, dict]:
    """Markdown and JSON of: the main table (mean over categories, best / worst view), CD and
    F-score per category, and the paper's directions in seed standard deviations."""
    merged = collect(results)
    names = {a.name: a for a in ABLATIONS}
    order = [a.name for a in ABLATIONS if a.name in merged]
    cats = sorted({c for by_seed in merged.values() for slot in by_seed.values() for c in slot["cats"]})
    cat_names = {c: next(s["cats"][c]["name"] for b in merged.values() for s in b.values() if c in s["cats"])
                 for c in cats}
    data: dict[str, Any] = {"rows": {}, "categories": cat_names, "runs_done": len(results),
                            "runs_planned": len(expected)}
    lines = [f"Runs finished: {len(results)} of {len(expected)}."
             + (f" Wall time of this invocation: {seconds / 60:.1f} min." if seconds else ""), "",
             "### Mean over categories (CD x10^3 on squared distances, F-score@0.001; mean ± std over seeds)", "",
             "| method | seeds | CD | F-score | best view CD | worst view CD |", "|---|---:|---:|---:|---:|---:|"]
    # The partial scored as the completion: as stored (every point, brought to the output's
    # count), then as the network's input. Fixed pairing seed and output size: the same for
    # every run.
    base_labels = {}
    for field, key, label in (("base", "baseline", BASELINE_LABEL), ("input", "input_baseline", INPUT_LABEL)):
        base_rows = [slot for b in merged.values() for slot in b.values() if all(c in slot[field] for c in cats)]
        if base_rows and cats:
            slot = base_rows[0]
            bcd = float(np.mean([slot[field][c]["cd"] for c in cats]))
            bf = float(np.mean([slot[field][c]["fscore"] for c in cats]))
            lines.append(f"| {label} | - | {bcd:.3f} | {bf:.3f} | | |")
            data[key] = {"cd": bcd, "fscore": bf, "per_category": {c: slot[field][c] for c in cats}}
            base_labels[key] = label
    for name in order:
        by_seed = merged[name]
        row = {k: _stats(_seed_values(by_seed, cats, f)) for k, f in
               (("cd", _mean_of("cd")), ("fscore", _mean_of("fscore")),
                ("best_view_cd", _view_of("best_cd")), ("worst_view_cd", _view_of("worst_cd")))}
        row["per_category"] = {c: {k: _stats([s["cats"][c][k] for _, s in sorted(by_seed.items()) if c in s["cats"]])
                                   for k in ("cd", "fscore")} for c in cats}
        row["per_view_cd"] = _per_view(by_seed, cats)
        data["rows"][name] = row
        lines.append(f"| {names[name].label} | {row['cd'][2]} | {_pm(row['cd'])} | {_pm(row['fscore'])} | "
                     f"{_pm(row['best_view_cd'])} | {_pm(row['worst_view_cd'])} |")
    for key, title in (("cd", "CD x10^3 per category"), ("fscore", "F-score@0.001 per category")):
        lines += ["", f"### {title} (mean ± std over seeds)", "",
                  "| method | " + " | ".join(cat_names[c] for c in cats) + " |",
                  "|---|" + "---:|" * len(cats)]
        for base, label in base_labels.items():
            lines.append(f"| {label} | " + " | ".join(f"{data[base]['per_category'][c][key]:.3f}"
                                                      for c in cats) + " |")
        for name in order:
            lines.append(f"| {names[name].label} | "
                         + " | ".join(_pm(data["rows"][name]["per_category"][c][key]) for c in cats) + " |")
    lines += ["", "### The paper's directions (mean CD over categories)", "",
              f"Verdict: \"holds\" or \"reversed\" when the difference is at least {VERDICT_STD:g} pooled seed "
              "standard deviations one way or the other, else \"unresolved\".", "",
              "| direction | lower CD expected | other | difference (other - expected) | in pooled seed std | verdict |",
              "|---|---|---|---:|---:|---|"]
    data["directions"] = []
    for better, worse, what in DIRECTIONS:
        if better not in data["rows"] or worse not in data["rows"]:
            continue
        (mb, sb, nb), (mw, sw, nw) = data["rows"][better]["cd"], data["rows"][worse]["cd"]
        diff = mw - mb
        pooled = math.sqrt((sb ** 2 + sw ** 2) / 2) if nb > 1 and nw > 1 else float("nan")
        z = diff / pooled if pooled > 0 else float("nan")
        call = verdict(diff, pooled)
        data["directions"].append({"direction": what, "better": better, "worse": worse, "difference": diff,
                                   "pooled_std": pooled, "in_std": z, "verdict": call,
                                   "threshold_std": VERDICT_STD})
        lines.append(f"| {what} | {better} | {worse} | {diff:+.3f} | "
                     f"{'-' if math.isnan(z) else f'{z:+.1f}'} | {call} |")
    missing = [r.key for r in expected if r.key not in {x['run'] for x in results}]
    if missing:
        lines += ["", f"Not finished ({len(missing)}): " + ", ".join(missing[:40]) + (" ..." if len(missing) > 40 else "")]
    times = [r["train_s"] for r in results]
    if times:
        lines += ["", f"Training time per run: median {np.median(times):.0f} s, total {sum(times) / 60:.1f} min "
                      f"(+ evaluation {sum(r['eval_s'] for r in results) / 60:.1f} min)."]
    return "\n".join(lines) + "\n", data


def _per_view(by_seed: dict[int, dict[str, Any]], cats: list[str]) -> dict[str, float]:
    """View index -> CD averaged over categories and seeds."""
    acc: dict[str, list[float]] = {}
    for slot in by_seed.values():
        for c in cats:
            for v, m in slot["views"].get(c, {}).get("views", {}).items():
                acc.setdefault(v, []).append(m["cd"])
    return {v: float(np.mean(x)) for v, x in sorted(acc.items(), key=lambda kv: int(kv[0]))}


# ---------------------------------------------------------------------------- figures


def figure_per_view(data: dict, path: Path) -> None:
    series = {name: (np.array([int(v) for v in row["per_view_cd"]]), np.array(list(row["per_view_cd"].values())))
              for name, row in data["rows"].items() if row["per_view_cd"]}
    img = line_chart(series, "test CD x1e3 by the partial's view (mean over categories, seeds)", "view",
                     size=(520, 1000))
    cv2.imwrite(str(path), img)


def figure_curves(out: Path, results: list[dict[str, Any]], path: Path) -> None:
    """Epoch-mean training loss of the first seed of every ablation, supervised and weak apart
    (their losses differ)."""
    panels = []
    for mode, keys in (("supervised", ("cd_l1",)), ("weak", ("wcd",))):
        series = {}
        for r in results:
            if r["training"]["mode"] != mode or r["seed"] != min(x["seed"] for x in results) or r["category"] not in (None, results[0]["category"]):
                continue
            recs = [json.loads(x) for x in (out / "runs" / r["run"] / "train" / "metrics.jsonl").read_text().splitlines() if x.strip()]
            steps = [x for x in recs if x.get("kind") == "step" and any(k in x for k in keys)]
            if not steps:
                continue
            y = np.array([next(x[k] for k in keys if k in x) for x in steps])
            width = max(1, len(y) // 40)  # a running mean keeps the curve readable
            smooth = np.convolve(y, np.ones(width) / width, mode="valid")
            series[r["ablation"]] = (np.array([x["step"] for x in steps])[width - 1:], smooth)
        title = "supervised: L1 Chamfer per step (running mean)" if mode == "supervised" else \
            "weak: weighted Chamfer (L_PC) per step (running mean)"
        panels.append(line_chart(series, title, "step", size=(480, 720)))
    cv2.imwrite(str(path), np.concatenate(panels, axis=1))


def figure_completions(out: Path, shards: Path, results: list[dict[str, Any]], path: Path, count: int = 8) -> None:
    """One test pair per category: image, partial, each ablation's completion (first seed), GT,
    all seen from the image's camera."""
    seed = min(r["seed"] for r in results)
    runs = {a.name: r for a in ABLATIONS for r in results if r["ablation"] == a.name and r["seed"] == seed}
    if not runs:
        return
    first = next(iter(runs.values()))
    # drawn at 224 px, the paper's image size, whatever size the networks read (they resize)
    cfg = dataclasses.replace(XMFnetConfig.from_dict(first["network"]), image_size=224)
    loader = eval_loader(DataSpec(shards=str(shards), split="test", workers=0), cfg, batch_size=count)
    picked = first_per_category(loader, count)
    preds = {}
    for name, r in runs.items():
        folder = out / "runs" / r["run"] / "train" / "checkpoints" / "last.pt"
        if not folder.exists():
            continue
        model = load_model(folder)
        rows = []
        with torch.no_grad():
            for p in picked:
                if r["category"] is not None and r["category"] != p["category"]:
                    rows.append(None)
                    continue
                image = None if model.config.unimodal else p["image"][None]
                rows.append(model(p["partial"][None], image)[0])
        preds[name] = rows
    sheet = []
    for i, p in enumerate(picked):
        K, R, t = (p[k].double().numpy() for k in ("K", "R", "t"))

        def cell(pts, text):
            cam = pts.double().numpy() @ R.T + t
            return labelled_cell(draw_points(cam, K, 224, 224, radius=1), text, 160)

        rgb = np.round(p["image"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
        cells = [labelled_cell(rgb, f"image ({p['category']})", 160), cell(p["partial"], "partial")]
        for name, rows in preds.items():
            cells.append(cell(rows[i], name) if rows[i] is not None else labelled_cell(np.zeros((224, 224, 3), np.uint8), name, 160))
        cells.append(cell(p["gt"], "ground truth"))
        sheet.append(np.concatenate(cells, axis=1))
    cv2.imwrite(str(path), np.concatenate(sheet, axis=0)[..., ::-1])


def report(out: Path, shards: Path, expected: list[Training], seconds: float | None, figures: bool = True) -> dict:
    results = [json.loads(p.read_text()) for p in sorted((out / "runs").glob("**/result.json"))]
    results = [r for r in results if r["run"] in {x.key for x in expected}]
    md, data = tables(results, expected, seconds)
    (out / "RESULTS.md").write_text(md)
    (out / "results.json").write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    if results and figures:
        figure_per_view(data, out / "per_view.png")
        figure_curves(out, results, out / "curves.png")
        figure_completions(out, shards, results, out / "completions.png")
    return data


# ---------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="study folder (rerun the same command to resume)")
    ap.add_argument("--scale", choices=sorted(SCALES), default="cpu",
                    help="cpu: procedural data on a CPU; paper: the paper's networks and schedules; quick: a smoke test")
    ap.add_argument("--quick", action="store_true", help="same as --scale quick")
    ap.add_argument("--shards", type=Path, help="use these shards (train.json, test.json) instead of generating data")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seeds", help="comma-separated seeds (default: the scale's, 0,1,2)")
    ap.add_argument("--epochs", type=int, help="override the scale's epochs")
    ap.add_argument("--batch-size", type=int, help="override every run's batch size (default: the recipe's)")
    ap.add_argument("--max-steps", type=int,
                    help="stop every run after this many steps (a dry run of a scale, e.g. --scale paper "
                         "--max-steps 2 checks its whole path on a CPU)")
    ap.add_argument("--only", help="comma-separated ablation names: " + ", ".join(a.name for a in ABLATIONS))
    ap.add_argument("--workers", type=int, default=1, help="loader and generation processes")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    ap.add_argument("--report-only", action="store_true", help="rewrite tables and figures, train nothing")
    args = ap.parse_args(argv)

    scale = SCALES["quick" if args.quick else args.scale]
    changes: dict[str, Any] = {}
    if args.seeds:
        changes["seeds"] = tuple(int(s) for s in args.seeds.split(","))
    if args.epochs:
        changes["epochs"] = args.epochs
    for name in ("batch_size", "max_steps"):
        value = getattr(args, name)
        if value is None:
            continue
        if value < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1, got {value}")
        changes[name] = value
    scale = dataclasses.replace(scale, **changes)
    only = tuple(x for x in (args.only or "").split(",") if x)
    unknown = set(only) - {a.name for a in ABLATIONS}
    if unknown:
        ap.error(f"unknown ablation(s) {sorted(unknown)}; choose from {[a.name for a in ABLATIONS]}")
    if args.shards is not None and not (args.shards / "train.json").is_file():
        ap.error(f"{args.shards}/train.json not found: --shards takes a folder written by vipc shard")
    if scale.objects == 0 and args.shards is None:
        ap.error(f"--scale {args.scale} needs --shards (e.g. the public release packed by vipc shard)")
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    shards = args.shards or prepare_data(scale, args.out, args.workers)
    if scale.per_category:
        present = set(json.loads((shards / "train.json").read_text())["categories"][k]["name"]
                      for k in json.loads((shards / "train.json").read_text())["categories"])
        scale = dataclasses.replace(scale, categories=tuple(c for c in scale.categories if c in present))
    runs = plan(scale, only)
    (args.out / "study.json").write_text(json.dumps({"argv": sys.argv[1:], "scale": dataclasses.asdict(scale),
                                                     "shards": str(shards)}, indent=1) + "\n")
    t0 = time.perf_counter()
    if not args.report_only:
        todo = [r for r in runs if not (args.out / "runs" / r.key / "result.json").is_file()]
        bar = tqdm(todo, desc="runs", unit="run", initial=len(runs) - len(todo), total=len(runs), dynamic_ncols=True)
        for run in bar:
            bar.set_postfix_str(run.key)
            res = execute(run, scale, shards, args.out, args.device, args.workers)
            m = res["summary"]["mean"]
            tqdm.write(f"{run.key}: CD {m['cd']:.3f} F {m['fscore']:.3f} ({res['train_s']:.0f} s training)")
            report(args.out, shards, runs, None, figures=False)  # a stopped study still has its tables
    data = report(args.out, shards, runs, None if args.report_only else time.perf_counter() - t0)
    print((args.out / "RESULTS.md").read_text())
    return 0 if data["runs_done"] else 1


if __name__ == "__main__":
    sys.exit(main())
