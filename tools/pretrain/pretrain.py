"""Pretrain the bundled XMFnet weights: one resumable command per model.

Usage:
    python tools/pretrain/pretrain.py --model supervised [--out runs/pretrain] [--threads 1]
    python tools/pretrain/pretrain.py --model weak
    python tools/pretrain/pretrain.py --model open-supervised [--debs DIR]   # on the open corpus
    python tools/pretrain/pretrain.py --model supervised --stage save      # commit-ready state, mid-run
    python tools/pretrain/pretrain.py --model supervised --stage eval      # score the last checkpoint
    python tools/pretrain/pretrain.py --model supervised --stage bundle    # copy it into xmfnet/pretrained/
    python tools/pretrain/pretrain.py --stage curves [--memoriser CD,F]     # both models' learning curves

Stages, each skipped when its output is complete, so the command resumes where it stopped:

* data of the procedural models: ``vipc generate --procedural all:{OBJECTS} --seed
  {PRETRAIN_SEED}`` with every object in the train split (the pretraining tree), and the demo's
  own tree (``--procedural all:8 --seed 0``), whose test split validates and scores the card;
* data of the open models: ``vipc corpus``, ``vipc generate --meshes`` of it, shards of its
  fixed train / val / test lists; val validates, test is scored only by the eval stage;
* data of the open-mix model: also a procedural tree (``MIX_OBJECTS`` a category), hard-linked
  with the corpus's tree into one and sharded with one train list (the corpus's and its own);
* shards: ``vipc shard`` of the trees;
* train: ``xmfnet train`` with the model's settings (``MODELS``); a rerun resumes exactly from
  ``last.pt`` (the run's config is frozen in its checkpoints);
* save: the run's resumable state (``last.pt`` with the optimizer, the logs and the curve's
  evaluations) into ``pretrain/<name>/``, for a run that goes on in a later session: commit it
  once per session, every version stays in the clone's history;
* eval: ``xmfnet eval`` of ``last.pt``: procedural models on the demo's test split and on a split
  nobody tuned on (``--procedural all:4 --seed {UNTUNED_SEED}``), open models on the corpus's
  val and test splits;
* bundle: the run has ended. Its weights (model state and config only) as
  ``xmfnet/pretrained/<name>.pt`` with a model card ``<name>.json`` (data, seeds, command, steps,
  wall time, machine, metrics, sha256), its training log ``<name>.metrics.jsonl`` and its output
  on a fixed probe input; ``pretrain/<name>/`` keeps only what the curves read (the curve's
  evaluations and the wall times): the resumable ``last.pt`` and the log leave the tree (a saved
  state stays in the history, at the commit that added it).

The seeds: procedural shapes are drawn from sha256(seed, synset, model name) and every model
name holds its seed, so trees of different seeds share no object. The demo and the tests use
seeds 0-7 and 1000; pretraining uses PRETRAIN_SEED and the untuned split UNTUNED_SEED
(tests/xmfnet/test_pretrained.py checks both against the demo's and the tests').
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from vipcdata.layout import sha256_file

ROOT = Path(__file__).resolve().parents[2]
PRETRAIN_SEED = 900_000
UNTUNED_SEED = 31_337
OBJECTS = 64  # per category, 8 categories: 512 objects, 12,288 pairs a epoch
DEMO_SEED, DEMO_OBJECTS = 0, 8
OPEN_REFINE = 0.12  # xmfnet eval --refine of the open models' extra rows
MIX_OBJECTS = 8  # per category: the procedural pairs the "open-mix" runs add to the corpus's train split


@dataclass(frozen=True)
class PretrainSpec:
    """One bundled model: its name, network and training options (``xmfnet train`` flags)."""

    name: str
    preset: str
    mode: str
    epochs: int
    milestones: str
    batch_size: int
    extra: tuple[str, ...] = ()
    # "procedural" (the procedural pretraining tree), "open" (the open corpus's train split;
    # docs/CORPUS.md) or "open-mix" (that split and MIX_OBJECTS procedural objects a category of
    # the pretraining tree's seed, in one set of shards); validated on the demo's test split
    # (procedural) or on the corpus's val split (open, open-mix).
    data: str = "procedural"
    # A bundled model to start from (xmfnet train --init-from), or "".
    init_from: str = ""

    @property
    def is_open(self) -> bool:
        return self.data in ("open", "open-mix")

    @property
    def val_split(self) -> str:
        return "val" if self.is_open else "test"

    def train_args(self, shards: Path, val: Path, out: Path, workers: int,
                   allow_changes: bool = False) -> list[str]:
        from xmfnet import pretrained

        init = ["--init-from", str(pretrained.weights_path(self.init_from))] if self.init_from else []
        return ["train", "--shards", str(shards), "--val-shards", str(val), "--val-split",
                self.val_split, "--out", str(out), "--mode", self.mode, "--preset", self.preset,
                "--epochs", str(self.epochs), "--milestones", self.milestones,
                "--batch-size", str(self.batch_size), "--workers", str(workers), "--save-every", "1",
                "--checkpoint-every", "100", "--no-progress", *self.extra, *init,
                *(["--allow-changes"] if allow_changes else [])]


# Schedules that fit the issue's ~8 core-hours per model at the step costs measured on this
# machine (docs/RESULTS.md section 5). Both runs began with 20 epochs and lr / 10 at epoch 16,
# and moved to 8 epochs with lr / 10 at 6 (supervised) and 7 with lr / 10 at 5 (weak) before
# their first milestone. The supervised run then went on from its epoch-8 state (lr 1e-4) with
# lr 1e-3 again until epoch 12 (a warm restart: its F-score had flattened at 1e-4), and 1e-4 for
# epoch 13. The open runs began with 40 epochs and lr / 10 at 30 and moved to 10 with lr / 10 at
# 8 at step 800 (supervised) and 600 (weak), so that each ends within one session's two cores;
# the weak run, whose steps cost more, then to 8 with lr / 10 at 6 at step 1100. The two
# continuations began with 5 and 4 epochs (lr / 10 at 4 and 3), moved to 10 and 8 (lr / 10 at 8
# and 6) at step 200 and to 7 and 5 (lr / 10 at 6 and 4) at step 400, before any of their
# validations was read: what one session's two cores finish, at the step cost they showed.
MODELS = {
    # The demo's loss (L1 Chamfer + 2 x DCD), the whole 2048-point partial in.
    "supervised": PretrainSpec("procedural-small-2048in", "small-2048in", "supervised", epochs=13,
                               milestones="12", batch_size=16, extra=("--dcd-weight", "2")),
    # The paper's weakly supervised recipe: resampled partials, symmetric mixup, the rendering
    # loss; the network of the same size with 8 fusion blocks and 2048 decoder points.
    "weak": PretrainSpec("procedural-small-2048in-weak", "small-2048in", "weak", epochs=7,
                         milestones="5", batch_size=16),
    # The same recipes on the open corpus's real meshes (train split), each starting from its
    # procedural model: the procedural data enters as pretraining (docs/RESULTS.md section 6).
    "open-supervised": PretrainSpec("open-small-2048in", "small-2048in", "supervised", epochs=10,
                                    milestones="8", batch_size=16, extra=("--dcd-weight", "2"),
                                    data="open", init_from="procedural-small-2048in"),
    "open-weak": PretrainSpec("open-small-2048in-weak", "small-2048in", "weak", epochs=8,
                              milestones="6", batch_size=16, data="open",
                              init_from="procedural-small-2048in-weak"),
    # Two continuations of the bundled supervised open model, side by side at about the same steps
    # and learning rates (set after the test split had been scored once; chosen between on val):
    # more steps on the real train split alone, and the same with procedural pairs mixed in, so
    # that the shapes real training lacks (cabinets) are rehearsed (docs/RESULTS.md section 6).
    # Mix won on val and is bundled; long is kept to rerun the comparison, not bundled.
    "open-supervised-long": PretrainSpec("open-small-2048in-long", "small-2048in", "supervised",
                                         epochs=7, milestones="6", batch_size=16,
                                         extra=("--dcd-weight", "2", "--lr", "3e-4"), data="open",
                                         init_from="open-small-2048in"),
    "open-supervised-mix": PretrainSpec("open-small-2048in-mix", "small-2048in", "supervised",
                                        epochs=5, milestones="4", batch_size=16,
                                        extra=("--dcd-weight", "2", "--lr", "3e-4"), data="open-mix",
                                        init_from="open-small-2048in"),
    # The mix model fine-tuned with the soft F-score term beside its loss (xmfnet.losses.
    # soft_fscore_loss; issue 34's "objective that rewards landing within the radius") at two
    # weights, side by side (the term's gradient norm was 1.3-1.6x the loss's at the start).
    # Set after the test split had been scored twice. The rule, written before either run's
    # validation was read: the one with the higher val F at its last step is bundled, and only
    # if that F is above the mix model's 0.690. Neither was (0.686, 0.685; docs/RESULTS.md
    # section 6): kept to rerun the comparison, not bundled.
    **{f"open-supervised-softf{w}": PretrainSpec(f"open-small-2048in-softf{w}", "small-2048in", "supervised",
                                                 epochs=3, milestones="2", batch_size=16,
                                                 extra=("--dcd-weight", "2", "--fscore-weight", str(w),
                                                        "--lr", "1e-4"),
                                                 data="open-mix", init_from="open-small-2048in-mix")
       for w in (1, 4)},
}


def run(cmd: list[str], env: dict[str, str], log: Path) -> None:
    """Run one of the toolkit's CLIs, its output appended to ``log`` and echoed."""
    print("+", " ".join(cmd), flush=True)
    with open(log, "a") as f:
        f.write(f"\n+ {' '.join(cmd)}  ({time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())})\n")
        f.flush()
        proc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)
    if proc.returncode:
        sys.exit(f"{cmd[0]} {cmd[1]} failed (exit {proc.returncode}); see {log}")


def cli(name: str) -> str:
    return str(Path(sys.executable).with_name(name))


def make_tree(tree: Path, seed: int, per_category: int, train_fraction: float, workers: int,
              env: dict[str, str], log: Path) -> None:
    """A procedural tree; a rerun skips the objects already made (``vipc generate`` resumes)."""
    run([cli("vipc"), "generate", "--procedural", f"all:{per_category}", "--seed", str(seed),
         "--train-fraction", str(train_fraction), "--out", str(tree), "--workers", str(workers),
         "--no-progress"], env, log)


def make_shards(tree: Path, shards: Path, split: str, workers: int, env: dict[str, str], log: Path) -> None:
    if not (shards / f"{split}.json").is_file():
        run([cli("vipc"), "shard", "--src", str(tree), "--out", str(shards), "--workers", str(workers)],
            env, log)


def make_open_data(out: Path, debs: Path | None, workers: int, env: dict[str, str], log: Path) -> Path:
    """The open corpus, its generated tree and its shards (train, val, test from the corpus's
    fixed lists); each step resumes. Returns the shards' folder."""
    corpus, tree, shards = out / "corpus", out / "open-data", out / "open-shards"
    manifest = corpus / "corpus.json"
    # a test-only build (the demo's) lacks the train and val splits: a full build completes it
    if not manifest.is_file() or json.loads(manifest.read_text()).get("splits") == ["test"]:
        run([cli("vipc"), "corpus", "--out", str(corpus), *(["--debs", str(debs)] if debs else []),
             "--no-progress"], env, log)
    run([cli("vipc"), "generate", "--meshes", str(corpus), "--train-fraction", "1", "--out", str(tree),
         "--workers", str(workers), "--no-progress"], env, log)
    if not (shards / "test.json").is_file():
        lists = ",".join(f"{s}={corpus / 'splits' / f'{s}_list.txt'}" for s in ("train", "val", "test"))
        # 32 objects a shard: enough shards for several loader workers and ranks
        run([cli("vipc"), "shard", "--src", str(tree), "--out", str(shards), "--split-lists", lists,
             "--maxcount", "32", "--workers", str(workers)], env, log)
    return shards


def link_trees(dest: Path, sources: list[Path]) -> None:
    """``dest``: one ShapeNet-ViPC tree of the object folders of ``sources``, their files hard
    links (no bytes copied; ``vipc shard`` refuses symbolic links that leave its tree). Model ids
    must differ between the sources: a procedural id holds its seed, a corpus id its package."""
    for src in sources:
        for modality in sorted(p for p in src.iterdir() if p.is_dir()):
            for file in sorted(f for f in modality.rglob("*") if f.is_file()):
                link = dest / modality.name / file.relative_to(modality)
                if link.exists():
                    if not link.samefile(file):
                        sys.exit(f"{link}: two trees hold {file.relative_to(modality)}")
                    continue
                link.parent.mkdir(parents=True, exist_ok=True)
                os.link(file, link)


def make_mix_data(out: Path, workers: int, env: dict[str, str], log: Path) -> Path:
    """Shards of the open corpus's train split and MIX_OBJECTS procedural objects a category
    (``vipc generate --procedural all:MIX_OBJECTS --seed PRETRAIN_SEED``: the first objects of
    the pretraining tree), shuffled together; needs :func:`make_open_data`'s tree. Returns the
    shards' folder (its train split only)."""
    procedural, mixed, shards = out / "mix-procedural", out / "mix-data", out / "mix-shards"
    make_tree(procedural, PRETRAIN_SEED, MIX_OBJECTS, 1.0, workers, env, log)
    if not (shards / "train.json").is_file():
        link_trees(mixed, [out / "open-data", procedural])
        lists = [out / "corpus" / "splits" / "train_list.txt", procedural / "train_list.txt"]
        (mixed / "train_list.txt").write_text("".join(p.read_text() for p in lists))
        run([cli("vipc"), "shard", "--src", str(mixed), "--out", str(shards), "--split-lists",
             f"train={mixed / 'train_list.txt'}", "--maxcount", "32", "--workers", str(workers)], env, log)
    return shards


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", choices=sorted(MODELS))
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "pretrain")
    ap.add_argument("--stage", choices=("train", "save", "eval", "bundle", "curves"), default="train",
                    help="train: data, shards and training (resumes); save / eval / bundle / curves: "
                         "see above.")
    ap.add_argument("--memoriser", help="CD,F of a memoriser on the validation split, drawn as a level "
                                        "(tools/studies/completion_ceilings.py).")
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "results" / "pretrain_curves.png",
                    help="the procedural models' chart; the open models' goes beside it as <stem>_open.png")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the training process.")
    ap.add_argument("--workers", type=int, default=1, help="loader and generation processes.")
    ap.add_argument("--debs", type=Path, help="open models: folder of the corpus's Debian packages "
                                               "(vipc corpus --debs).")
    ap.add_argument("--allow-changes", action="store_true",
                    help="continue a run from a checkpoint made with other MODELS settings "
                         "(xmfnet train --allow-changes; recorded in metrics.jsonl).")
    args = ap.parse_args()
    if args.stage == "curves":
        memoriser = tuple(float(v) for v in args.memoriser.split(",")) if args.memoriser else None
        print(f"wrote {curves(args.out, args.png, memoriser)}")
        print(f"wrote {curves(args.out, args.png.with_name(args.png.stem + '_open.png'), None, 'open')}")
        return
    if args.model is None:
        ap.error("--model is required for this stage")
    spec = MODELS[args.model]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log = out / f"{args.model}.log"
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "GOMP_SPINCOUNT": "10000"}
    if spec.is_open:
        train_shards = val_shards = make_open_data(out, args.debs, args.workers, env, log)
        if spec.data == "open-mix":
            train_shards = make_mix_data(out, args.workers, env, log)
        # the test split is scored here only, once training is over (docs/CORPUS.md)
        evals = {"open-test": (val_shards, "test"), "open-val": (val_shards, "val")}
    else:
        data, demo, untuned = out / "data", out / "demo-data", out / "untuned-data"
        make_tree(data, PRETRAIN_SEED, OBJECTS, 1.0, args.workers, env, log)
        make_tree(demo, DEMO_SEED, DEMO_OBJECTS, 0.8, args.workers, env, log)
        train_shards, val_shards = out / "shards", out / "demo-shards"
        make_shards(data, train_shards, "train", args.workers, env, log)
        make_shards(demo, val_shards, "test", args.workers, env, log)
        evals = {"demo-test": (val_shards, "test"), "untuned-test": (out / "untuned-shards", "test")}
    run_dir = out / spec.name
    if args.stage == "train":
        train(spec, train_shards, val_shards, run_dir, args, env, log)
        return
    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        sys.exit(f"{last} does not exist: run --stage train first")
    if args.stage == "save":
        save_state(spec, run_dir, last)
        return
    if args.stage == "eval":
        if spec.data == "procedural":
            make_tree(untuned, UNTUNED_SEED, 4, 0.0, args.workers, env, log)
            make_shards(untuned, out / "untuned-shards", "test", args.workers, env, log)
        for split_name, (shards, split) in evals.items():
            # on the open splits, also the completions after --refine at the setting chosen on the
            # val split with the procedural model before these runs (docs/RESULTS.md section 5)
            variants = {"": []}
            if spec.is_open:
                variants["-refine"] = ["--refine", str(OPEN_REFINE)]
            for suffix, extra in variants.items():
                run([cli("xmfnet"), "eval", "--checkpoint", str(last), "--shards", str(shards), "--split",
                     split, "--workers", str(args.workers), *extra,
                     "--out", str(run_dir / f"eval-{split_name}{suffix}")], env, log)
        # the same evaluation as the curve's: a point at last.pt's step when training stopped between two
        point = run_dir / "curve" / f"step-{_step(last):06d}"
        if not point.exists():
            shutil.copytree(run_dir / ("eval-open-val" if spec.is_open else "eval-demo-test"), point)
        return
    bundle(spec, run_dir, last)


def curve_steps(total: int) -> list[int]:
    """Where training pauses for a validation of the learning curve: 50, 100, 200, ... (log-spaced,
    doubling), then every 1,600 steps, and the last step."""
    steps, s = [], 50
    while s < total:
        steps.append(s)
        s = s * 2 if s < 1600 else s + 1600
    return steps + [total]


STATE = ROOT / "pretrain"


def train(spec: PretrainSpec, train_shards: Path, val_shards: Path, run_dir: Path, args,
          env: dict[str, str], log: Path) -> None:
    """Train in segments that end at ``curve_steps``; after each, ``xmfnet eval`` of the checkpoint
    on the validation split (``spec.val_split`` of ``val_shards``) into ``run_dir/curve/step-N``. A segment resumes
    exactly where the last one stopped (``xmfnet train`` resumes from ``last.pt``, mid-epoch too);
    a run folder that does not exist yet starts from the committed state (``pretrain/<name>``)."""
    if not run_dir.exists() and (STATE / spec.name / "last.pt").is_file():
        (run_dir / "checkpoints").mkdir(parents=True)
        shutil.copy(STATE / spec.name / "last.pt", run_dir / "checkpoints" / "last.pt")
        for item in ("metrics.jsonl", "wall_time.jsonl", "curve"):
            src = STATE / spec.name / item
            if src.is_dir():
                shutil.copytree(src, run_dir / item)
            elif src.is_file():
                shutil.copy(src, run_dir / item)
    pairs = json.loads((train_shards / "train.json").read_text())["pairs"]
    total = spec.epochs * (pairs // spec.batch_size)
    for stop in curve_steps(total):
        point = run_dir / "curve" / f"step-{stop:06d}"
        if (point / "metrics.json").is_file():
            continue
        t0 = time.time()
        run([cli("xmfnet"), *spec.train_args(train_shards, val_shards, run_dir, args.workers,
                                              args.allow_changes),
             "--max-steps", str(stop)], env, log)
        with open(run_dir / "wall_time.jsonl", "a") as f:
            f.write(json.dumps({"until_step": stop, "seconds": round(time.time() - t0, 1),
                                "threads": args.threads, "machine": platform.processor() or platform.machine(),
                                "cpus": os.cpu_count()}) + "\n")
        run([cli("xmfnet"), "eval", "--checkpoint", str(run_dir / "checkpoints" / "last.pt"),
             "--shards", str(val_shards), "--split", spec.val_split, "--workers", str(args.workers),
             "--out", str(point)], env, log)


def curve_points(run_dir: Path) -> list[tuple[int, dict]]:
    """(step, metrics.json summary) of a run's learning-curve evaluations, in step order; from the
    run folder, else from the committed state."""
    for root in (run_dir, STATE / run_dir.name):
        found = sorted(root.glob("curve/step-*/metrics.json"))
        if found:
            return [(int(p.parent.name.split("-")[1]), json.loads(p.read_text())) for p in found]
    return []


CHART_TITLES = {"procedural": "validation CD x1e3 (demo test split)",
                "open": "validation CD x1e3 (open corpus val split)"}


def curves(out: Path, png: Path, memoriser: tuple[float, float] | None, data: str = "procedural") -> Path:
    """Validation CD and F-score against training steps (log x) of every model trained on
    ``data`` (``"procedural"`` or ``"open"``: each family validates on its own split, so each
    has its chart), with the partial's level (the stored partial scored as the completion)
    and a memoriser's (procedural only)."""
    import cv2
    import numpy as np

    from xmfnet.plot import line_chart

    panels = {"cd": {}, "fscore": {}}
    levels: dict[str, tuple[float, float]] = {}
    span = [math.inf, -math.inf]
    family = [s for s in MODELS.values() if s.is_open == (data == "open")]
    by_name = {s.name: s for s in family}

    def start_step(spec: PretrainSpec) -> int:
        """Where a continuation of the chart's runs begins: the steps of the runs it continues."""
        if spec.init_from not in by_name:
            return 0
        start = curve_points(out / spec.init_from)
        return (start[-1][0] if start else 0) + start_step(by_name[spec.init_from])

    for spec in family:
        points = curve_points(out / spec.name)
        if not points:
            continue
        offset = start_step(spec)
        x = np.log10([s + offset for s, _ in points])
        span = [min(span[0], x[0]), max(span[1], x[-1])]
        for k in panels:
            panels[k][spec.name.removeprefix("procedural-")] = (x, np.array([m["mean"][k] for _, m in points]))
        base = points[-1][1]["baseline"]["mean"]
        levels["partial"] = (base["cd"], base["fscore"])
    if memoriser and data == "procedural":
        levels["memoriser"] = memoriser
    for name, (cd, f) in levels.items():
        panels["cd"][name] = (np.array(span), np.array([cd, cd]))
        panels["fscore"][name] = (np.array(span), np.array([f, f]))
    img = np.concatenate([line_chart(panels["cd"], CHART_TITLES[data], "log10 step", (480, 560)),
                          line_chart(panels["fscore"], "validation F-score@0.001", "log10 step", (480, 560))], axis=1)
    png.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(png), img)
    return png


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def open_data_card(corpus: Path, spec: PretrainSpec) -> dict:
    """What an open model's card says of its data: the commands, the packages with their versions
    and licences, the models per split, and the procedural model it started from."""
    manifest = json.loads((corpus / "corpus.json").read_text())
    counts = {s: sum(m["split"] == s for m in manifest["models"]) for s in ("train", "val", "test")}
    licences = sorted({(m["package"], m["licence"]) for m in manifest["models"] if m["split"] == "train"})
    return {"corpus": "vipc corpus (docs/CORPUS.md)", "packages": manifest["packages"],
            "models": counts, "train_licences": [f"{p}: {lic}" for p, lic in licences],
            "generate": "vipc generate --meshes CORPUS --train-fraction 1 (defaults otherwise)",
            "shards": "vipc shard --split-lists train=,val=,test= the corpus's splits/*_list.txt",
            "validation": "the corpus's val split", "init_from": spec.init_from,
            **({"procedural_mix": f"vipc generate --procedural all:{MIX_OBJECTS} --seed {PRETRAIN_SEED} "
                                  "--train-fraction 1, shuffled into the same shards"}
               if spec.data == "open-mix" else {})}


def option_changes(records: list[dict]) -> list[dict]:
    """The ``kind="override"`` records of a run's log as (step, changes), each once (a resume
    that stopped before its first step logged its changes again before ``xmfnet train`` kept
    them to one record)."""
    changes: list[dict] = []
    for r in (r for r in records if r["kind"] == "override"):
        change = {"step": r["step"], "changes": r["changes"]}
        if change not in changes:
            changes.append(change)
    return changes


def bundle(spec: PretrainSpec, run_dir: Path, last: Path) -> None:
    """Weights and model card into the package (``xmfnet/pretrained``)."""
    import numpy as np
    import torch

    from xmfnet import pretrained
    from xmfnet.checkpoints import save_model_file
    from xmfnet.config import XMFnetConfig
    from xmfnet.inference import load_model

    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    dest = pretrained.HERE
    weights = pretrained.weights_path(spec.name)
    save_model_file(weights, XMFnetConfig.from_dict(ckpt["model_config"]), ckpt["model"],
                    train_config=ckpt["train_config"], epoch=ckpt["epoch"], step=ckpt["step"])
    model = load_model(weights)
    with torch.no_grad():
        np.save(pretrained.probe_path(spec.name), model(*pretrained.probe_input(model.config)).numpy())
    walls = [json.loads(line) for line in (run_dir / "wall_time.jsonl").read_text().splitlines()]
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    evals = {}
    for split_name in ("demo-test", "untuned-test", "open-val", "open-test", "open-val-refine",
                       "open-test-refine"):
        path = run_dir / f"eval-{split_name}" / "metrics.json"
        if path.is_file():
            summary = json.loads(path.read_text())
            evals[split_name] = {k: summary[k] for k in ("mean", "overall", "baseline", "input_baseline",
                                                         "per_category", "gt_selection", "refine")
                                 if k in summary}
    card = {
        "name": spec.name, "preset": spec.preset, "mode": spec.mode,
        "data": open_data_card(run_dir.parent / "corpus", spec) if spec.is_open else {
            "pretrain": f"vipc generate --procedural all:{OBJECTS} --seed {PRETRAIN_SEED} --train-fraction 1.0",
            "validation": f"vipc generate --procedural all:{DEMO_OBJECTS} --seed {DEMO_SEED} (test split)",
            "untuned_test": f"vipc generate --procedural all:4 --seed {UNTUNED_SEED} --train-fraction 0.0",
            "shards": "vipc shard (--order shuffled); the steps before the switch that wall_sessions "
                      "notes read one shard in sorted order, a category at a time"},
        "command": f"python tools/pretrain/pretrain.py --model {next(k for k, v in MODELS.items() if v == spec)}",
        "train_args": spec.train_args(Path("SHARDS"), Path("VAL"), Path("OUT"), 1)[1:],
        "epoch": ckpt["epoch"], "step": ckpt["step"],
        # train_args are the last segment's; the options a resume changed, and the step from
        # which each applied (the epochs a run was extended to are not compared, so not listed:
        # docs/RESULTS.md section 5 has the whole schedule history)
        "option_changes": option_changes(records),
        "wall_seconds": round(sum(w["seconds"] for w in walls), 1), "wall_sessions": walls,
        "cpu": cpu_name(), "torch": torch.__version__,
        "note": "wall time on a 2-core VM shared with other work (load average 6-9 for most of it): "
                "not the cost of a step; tools/pretrain/step_cost.py measures that",
        "eval": evals,
        "sha256": sha256_file(weights),
    }
    (dest / f"{spec.name}.json").write_text(json.dumps(card, indent=1) + "\n")
    shutil.copy(run_dir / "metrics.jsonl", dest / f"{spec.name}.metrics.jsonl")
    save_state(spec, run_dir, last, ended=True)
    print(f"bundled {weights} ({weights.stat().st_size / 1e6:.1f} MB), card {dest / (spec.name + '.json')}")


def save_state(spec: PretrainSpec, run_dir: Path, last: Path, ended: bool = False) -> None:
    """The run's resumable state (``last.pt`` with the optimizer, the logs, the curve's
    evaluations) into ``pretrain/<name>/``, from which ``--stage train`` goes on on a fresh
    clone. Commit it once per session: every version stays in the clone's history.

    ``ended``: the run is bundled; only the curve's evaluations and the wall times stay (its log
    is ``xmfnet/pretrained/<name>.metrics.jsonl``, one home per file)."""
    state = STATE / spec.name
    shutil.rmtree(state, ignore_errors=True)
    state.mkdir(parents=True)
    items = ("wall_time.jsonl",) if ended else ("last.pt", "metrics.jsonl", "wall_time.jsonl")
    for item in items:
        shutil.copy(last if item == "last.pt" else run_dir / item, state / item)
    for point in sorted((run_dir / "curve").glob("step-*/metrics.json")):
        (state / "curve" / point.parent.name).mkdir(parents=True, exist_ok=True)
        shutil.copy(point, state / "curve" / point.parent.name / "metrics.json")
    what = "the curve and wall times" if ended else "the state"
    print(f"saved {what} of {spec.name} (step {_step(last)}) in {state}")


def _step(checkpoint: Path) -> int:
    import torch

    return torch.load(checkpoint, map_location="cpu", weights_only=True)["step"]


if __name__ == "__main__":
    main()
