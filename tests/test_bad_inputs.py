"""Every command of `vipc` and `xmfnet` against each class of bad input.

A refused run exits 2 (usage) or 1 (data) with one line naming the option or file and what is
wrong, never a traceback, and leaves every folder as it was. An option that is accepted but
would change nothing gets one warning line and the run goes on. Most rows run in process
(click's CliRunner); the rows marked ``subprocess`` run the real console entry points, to show
what a terminal sees.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from vipcdata.cli import main as vipc
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.storage.shards import ShardConfig, shard_tree
from xmfnet.checkpoints import save_model_file
from xmfnet.cli import main as xmf
from xmfnet.config import get_config
from xmfnet.nn import XMFnet


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict[str, str]:
    """Paths the rows refer to by name: good inputs to stand beside the bad one, and bad ones."""
    root = tmp_path_factory.mktemp("bad_inputs")
    tasks = procedural_tasks([("chair", 2), ("airplane", 2)], seed=0)
    generate(tasks, root / "tree", GenerateConfig(views=2, size=64, points=256), progress=False,
             log=lambda m: None)
    shard_tree(root / "tree", root / "shards", ShardConfig(image_size=0), workers=1,
               progress=False, log=lambda m: None)
    shutil.copytree(root / "shards", root / "shards-extra")
    (root / "shards-extra" / "notes.json").write_text('{"schema": "vipc-shards", "samples": ')
    (root / "shards-foreign").mkdir()
    shutil.copy(root / "shards" / "train.json", root / "shards-foreign" / "train.json")
    for tar in (root / "shards").glob("train-*.tar"):
        shutil.copy(tar, root / "shards-foreign" / tar.name)
    (root / "shards-foreign" / "other.json").write_text('{"schema": "something-else"}')
    (root / "ckpt").mkdir()
    for name, unimodal in (("small", False), ("uni", True)):
        cfg = get_config("small", unimodal=unimodal)
        save_model_file(root / "ckpt" / f"{name}.pt", cfg, XMFnet(cfg).state_dict(), epoch=0)
    (root / "empty").mkdir()
    (root / "notes.txt").write_text("not a checkpoint, cloud or image\n")
    (root / "broken.pt").write_bytes((root / "ckpt" / "small.pt").read_bytes()[:300])
    (root / "bad.json").write_text('{"views": [{"azimuth": 10, ')
    (root / "noviews.json").write_text('{"cameras": []}')
    (root / "badpoints.npy").write_bytes(b"\x93NUMPY garbage")
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(256, 3)).astype(np.float32)
    np.save(root / "partial.npy", pts / np.linalg.norm(pts, axis=1, keepdims=True))
    cv2.imwrite(str(root / "image.png"), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    cameras = next((root / "tree").rglob("cameras.json"))
    shutil.copy(cameras, root / "cameras.json")
    return {"root": str(root), "tree": str(root / "tree"), "shards": str(root / "shards"),
            "manifest": str(root / "shards" / "train.json"),
            "shards_extra": str(root / "shards-extra"),
            "shards_foreign": str(root / "shards-foreign"),
            "ckpt": str(root / "ckpt" / "small.pt"), "uni": str(root / "ckpt" / "uni.pt"),
            "empty": str(root / "empty"), "text": str(root / "notes.txt"),
            "broken": str(root / "broken.pt"), "badjson": str(root / "bad.json"),
            "noviews": str(root / "noviews.json"), "badnpy": str(root / "badpoints.npy"),
            "partial": str(root / "partial.npy"), "image": str(root / "image.png"),
            "cameras": str(root / "cameras.json"), "missing": str(root / "nowhere" / "x.json")}


@dataclass(frozen=True)
class Row:
    """One bad input: the command line ({name} from ``env``, {out} a fresh folder's child),
    the exit status, and the text the one error (or warning) line must hold."""

    cli: str  # "vipc" or "xmfnet"
    args: str
    code: int
    culprit: str
    warning: bool = False  # a warning line and the run goes on, instead of a refusal
    subprocess: bool = False


# Options that keep a run that goes on (the warning rows) small.
TRAIN = "train --shards {shards} --out {out} --preset small --workers 0 --no-progress"
TINY_TRAIN = TRAIN + " --batch-size 2 --max-steps 1"
EVAL = "eval --checkpoint {ckpt} --shards {shards} --split train --workers 0 --out {out}"
COMPLETE = "complete --checkpoint {ckpt} --partial {partial} --image {image} --out {out}/done.ply"
GENERATE = "generate --procedural chair:1 --views 1 --size 32 --points 64 --out {out} --no-progress"
SHARD = "shard --src {tree} --out {out} --no-progress"

ROWS = {
    # --- xmfnet train
    "train: missing manifest": Row("xmfnet", "train --shards {missing} --out {out}", 2, "x.json does not exist"),
    "train: empty folder": Row("xmfnet", "train --shards {empty} --out {out}", 2, "train.json does not exist"),
    "train: corrupt manifest": Row("xmfnet", "train --shards {badjson} --out {out}", 2, "bad.json"),
    "train: --out is a file": Row("xmfnet", "train --shards {shards} --out {text}", 2, "--out"),
    "train: --init-from not a checkpoint": Row("xmfnet", TRAIN + " --batch-size 2 --init-from {text}", 2, "--init-from"),
    "train: --init-from truncated": Row("xmfnet", TRAIN + " --batch-size 2 --init-from {broken}", 2, "--init-from"),
    "train: --image-weights not a state dict": Row("xmfnet", TRAIN + " --batch-size 2 --image-weights {text}", 2, "--image-weights"),
    "train: --epochs 0": Row("xmfnet", TRAIN + " --epochs 0", 2, "--epochs", subprocess=True),
    "train: --max-steps -1": Row("xmfnet", TRAIN + " --max-steps -1", 2, "--max-steps"),
    "train: --save-every 0": Row("xmfnet", TRAIN + " --save-every 0", 2, "--save-every"),
    "train: --workers -1": Row("xmfnet", TRAIN + " --workers -1", 2, "--workers"),
    "train: --lr -1": Row("xmfnet", TRAIN + " --lr -1", 2, "--lr"),
    "train: --lr 0": Row("xmfnet", TRAIN + " --lr 0", 2, "--lr"),
    "train: --batch-size 0": Row("xmfnet", TRAIN + " --batch-size 0", 2, "--batch-size"),
    "train: fewer pairs than one batch": Row("xmfnet", TRAIN, 2, "make no full batch of 128", subprocess=True),
    "train: --steps-per-epoch with a manifest": Row("xmfnet", TRAIN + " --batch-size 2 --steps-per-epoch 3", 2, "--steps-per-epoch"),
    "train: --image-weights with --init-from": Row("xmfnet", TRAIN + " --batch-size 2 --init-from {ckpt} --image-weights {ckpt}", 2, "--image-weights and --init-from"),
    "train: --image-weights with --unimodal": Row("xmfnet", TRAIN + " --batch-size 2 --unimodal --image-weights {ckpt}", 2, "--image-weights"),
    "train: unknown --realism": Row("xmfnet", TRAIN + " --batch-size 2 --realism fog", 2, "--realism"),
    "train: unknown --sensor": Row("xmfnet", TRAIN + " --batch-size 2 --sensor lidar", 2, "--sensor"),
    "train: --backgrounds-dir without backgrounds": Row("xmfnet", TINY_TRAIN + " --backgrounds-dir {empty}", 0, "--backgrounds-dir", warning=True),
    "train: --sensor-noise without --sensor": Row("xmfnet", TINY_TRAIN + " --sensor-noise per-epoch", 0, "--sensor-noise", warning=True),
    "train: --silhouette-source threshold, supervised": Row("xmfnet", TINY_TRAIN + " --silhouette-source threshold", 0, "--silhouette-source", warning=True),
    "train: --realism calibration, supervised": Row("xmfnet", TINY_TRAIN + " --realism calibration", 0, "--realism calibration", warning=True),
    # --- xmfnet eval
    "eval: missing checkpoint": Row("xmfnet", "eval --checkpoint {missing} --shards {shards}", 2, "--checkpoint"),
    "eval: checkpoint not a checkpoint": Row("xmfnet", EVAL.replace("{ckpt}", "{text}"), 2, "--checkpoint"),
    "eval: truncated checkpoint": Row("xmfnet", EVAL.replace("{ckpt}", "{broken}"), 2, "--checkpoint", subprocess=True),
    "eval: empty folder": Row("xmfnet", EVAL.replace("{shards}", "{empty}"), 2, "test.json does not exist".replace("test", "train")),
    "eval: --batch-size 0": Row("xmfnet", EVAL + " --batch-size 0", 2, "--batch-size"),
    "eval: --workers -1": Row("xmfnet", EVAL + " --workers -1", 2, "--workers"),
    "eval: --realism calibration": Row("xmfnet", EVAL + " --realism calibration", 0, "--realism calibration", warning=True),
    "eval: --backgrounds-dir without backgrounds": Row("xmfnet", EVAL + " --backgrounds-dir {empty}", 0, "--backgrounds-dir", warning=True),
    # --- xmfnet complete
    "complete: missing partial": Row("xmfnet", COMPLETE.replace("{partial}", "{missing}"), 2, "--partial"),
    "complete: partial not a cloud": Row("xmfnet", COMPLETE.replace("{partial}", "{text}"), 2, "--partial"),
    "complete: corrupt partial": Row("xmfnet", COMPLETE.replace("{partial}", "{badnpy}"), 2, "--partial"),
    "complete: image not an image": Row("xmfnet", COMPLETE.replace("{image}", "{text}"), 2, "--image"),
    "complete: corrupt cameras.json": Row("xmfnet", COMPLETE + " --camera {badjson}", 2, "--camera", subprocess=True),
    "complete: cameras.json without views": Row("xmfnet", COMPLETE + " --camera {noviews}", 2, "--camera"),
    "complete: --view out of range": Row("xmfnet", COMPLETE + " --camera {cameras} --view 7", 2, "--view"),
    "complete: --out of an unwritable type": Row("xmfnet", COMPLETE.replace("done.ply", "done.npy"), 2, "--out"),
    "complete: --partial and --depth": Row("xmfnet", COMPLETE + " --depth {image}", 2, "--partial"),
    "complete: no image for a multimodal model": Row("xmfnet", COMPLETE.replace(" --image {image}", ""), 2, "--image"),
    "complete: --depth-scale 0": Row("xmfnet", COMPLETE.replace("--partial {partial} --image {image}", "--depth {image} --rgb {image} --intrinsics {badjson}") + " --depth-scale 0", 2, "--depth-scale"),
    "complete: --view without --camera": Row("xmfnet", COMPLETE + " --view 1", 0, "--view", warning=True),
    "complete: --depth-scale without --depth": Row("xmfnet", COMPLETE + " --depth-scale 10", 0, "--depth-scale", warning=True),
    "complete: image for a unimodal model": Row("xmfnet", COMPLETE.replace("{ckpt}", "{uni}"), 0, "--image", warning=True),
    # --- xmfnet import-checkpoint / export-checkpoint
    "import-checkpoint: missing": Row("xmfnet", "import-checkpoint {missing} --out {out}/a.pt", 2, "REFERENCE"),
    "import-checkpoint: not a checkpoint": Row("xmfnet", "import-checkpoint {text} --out {out}/a.pt", 2, "notes.txt"),
    "import-checkpoint: truncated": Row("xmfnet", "import-checkpoint {broken} --out {out}/a.pt", 2, "broken.pt"),
    "export-checkpoint: missing": Row("xmfnet", "export-checkpoint {missing} --out {out}/a.pth", 2, "OURS"),
    "export-checkpoint: not a checkpoint": Row("xmfnet", "export-checkpoint {text} --out {out}/a.pth", 2, "notes.txt"),
    "export-checkpoint: truncated": Row("xmfnet", "export-checkpoint {broken} --out {out}/a.pth", 2, "broken.pt"),
    # --- vipc generate
    "generate: missing meshes": Row("vipc", "generate --meshes {missing} --out {out}", 2, "x.json"),
    "generate: empty folder": Row("vipc", "generate --meshes {empty} --out {out}", 2, "empty"),
    "generate: --meshes and --procedural": Row("vipc", GENERATE + " --meshes {empty}", 2, "--meshes or --procedural"),
    "generate: unknown family": Row("vipc", "generate --procedural teapot:1 --out {out}", 2, "teapot"),
    "generate: --views 0": Row("vipc", GENERATE + " --views 0", 2, "--views"),
    "generate: --complete-points below --points": Row("vipc", GENERATE + " --complete-points 32", 2, "--complete-points", subprocess=True),
    "generate: --train-fraction 2": Row("vipc", GENERATE + " --train-fraction 2", 2, "--train-fraction"),
    "generate: corrupt --sensor file": Row("vipc", GENERATE + " --partial-method depth --sensor {badjson}", 2, "bad.json"),
    "generate: --ray-cpus-per-task 0": Row("vipc", GENERATE + " --executor ray --ray-cpus-per-task 0", 2, "--ray-cpus-per-task"),
    "generate: --category with --procedural": Row("vipc", GENERATE + " --category airplane", 0, "--category", warning=True),
    "generate: --ray-address with the local executor": Row("vipc", GENERATE + " --ray-address auto --ray-cpus-per-task 0", 0, "--ray-address and --ray-cpus-per-task", warning=True),
    # --- vipc shard
    "shard: missing source": Row("vipc", "shard --src {missing} --out {out}", 2, "--src"),
    "shard: --split-lists and --by-object": Row("vipc", SHARD + " --split-lists a.txt --by-object 0.5", 2, "--split-lists or --by-object"),
    "shard: --by-object 2": Row("vipc", SHARD + " --by-object 2", 2, "--by-object"),
    "shard: missing split list": Row("vipc", SHARD + " --split-lists train={missing}", 2, "x.json"),
    "shard: bad --maxsize": Row("vipc", SHARD + " --maxsize lots", 2, "lots"),
    "shard: --staging without a URL": Row("vipc", SHARD + " --staging {empty}", 2, "--staging"),
    # --- vipc inspect / preview / repair-pickles
    "inspect: missing": Row("vipc", "inspect {missing}", 2, "PATH"),
    "inspect: empty folder": Row("vipc", "inspect {empty} --samples 0", 2, "no shard manifests"),
    "inspect: not a shard file": Row("vipc", "inspect {text} --samples 0", 1, "notes.txt"),
    "inspect: corrupt json beside a good manifest": Row("vipc", "inspect {shards_extra} --samples 0", 1, "notes.json", subprocess=True),
    "inspect: foreign json beside a good manifest": Row("vipc", "inspect {shards_foreign} --samples 0", 1, "other.json"),
    "preview: missing": Row("vipc", "preview {missing}", 2, "TARGET"),
    "preview: empty folder": Row("vipc", "preview {empty}", 2, "neither a dataset root"),
    "repair-pickles: empty folder": Row("vipc", "repair-pickles {empty}", 2, "no .dat files"),
}


def snapshot(*folders: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below ``folders``: size and modification time."""
    seen = {}
    for folder in folders:
        for p in [folder, *folder.rglob("*")]:
            st = p.stat()
            seen[str(p)] = (st.st_size if p.is_file() else -1, st.st_mtime_ns)
    return seen


def run(row: Row, argv: list[str]) -> tuple[int, str]:
    """Exit status and stderr of the command, in process or as the console script."""
    if row.subprocess:
        module = "vipcdata.cli" if row.cli == "vipc" else "xmfnet.cli"
        proc = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True,
                              text=True, env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
        return proc.returncode, proc.stderr + proc.stdout
    result = CliRunner().invoke(vipc if row.cli == "vipc" else xmf, argv)
    text = result.stderr + result.stdout
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        import traceback

        text += "".join(traceback.format_exception(result.exception))
    return result.exit_code, text


@pytest.mark.parametrize("name", list(ROWS))
def test_bad_input(name, env, tmp_path):
    row = ROWS[name]
    out = tmp_path / "out"
    argv = [a.format(out=out, **env) for a in row.args.split()]
    before = snapshot(Path(env["root"]), tmp_path)
    code, text = run(row, argv)
    assert "Traceback" not in text, text
    assert code == row.code, text
    lines = text.splitlines()
    if row.warning:
        warnings = [x for x in lines if x.startswith("warning:")]
        assert len(warnings) == 1 and row.culprit in warnings[0], text
        assert not [x for x in lines if x.startswith(("Error", "PROBLEM"))], text
        return
    errors = [x for x in lines if x.startswith(("Error", "PROBLEM"))]
    assert len(errors) == 1, text
    assert row.culprit in errors[0], text
    assert snapshot(Path(env["root"]), tmp_path) == before, "a refused run changed a folder"


@pytest.mark.parametrize("command", ["train", "eval"])
def test_mistyped_shards_folder(env, tmp_path, command):
    args = ["--out", str(tmp_path / "out")] + (["--checkpoint", env["ckpt"]] if command == "eval" else [])
    code, text = run(Row("xmfnet", "", 2, ""), [command, "--shards", env["shards"] + "-typo", *args])
    assert code == 2 and "Traceback" not in text and "-typo" in text and "does not exist" in text
    assert not (tmp_path / "out").exists()


def test_eval_of_a_loose_checkpoint_writes_beside_it(env, tmp_path):
    """Without --out, a checkpoint outside a run's checkpoints/ folder gets its results in a
    folder beside it named after it, not in its parent's parent."""
    loose = tmp_path / "work" / "airplane.pt"
    loose.parent.mkdir()
    shutil.copy(env["ckpt"], loose)
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(loose), "--shards", env["shards"],
                                      "--split", "train", "--workers", "0"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "work" / "airplane-eval-train" / "metrics.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    shutil.copy(env["ckpt"], run_dir / "checkpoints" / "last.pt")
    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", str(run_dir / "checkpoints" / "last.pt"),
                                      "--shards", env["shards"], "--split", "train", "--workers", "0"])
    assert result.exit_code == 0, result.output
    assert (run_dir / "eval-train" / "metrics.json").is_file()


def test_a_resumed_run_says_image_weights_are_not_applied(env, tmp_path):
    """--image-weights only seeds a fresh network: on resume the line that reports the resume
    says it was not applied."""
    args = ["train", "--shards", env["shards"], "--out", str(tmp_path / "run"), "--preset", "small",
            "--workers", "0", "--no-progress", "--batch-size", "2"]
    first = CliRunner().invoke(xmf, [*args, "--max-steps", "1"])
    assert first.exit_code == 0, first.output
    again = CliRunner().invoke(xmf, [*args, "--max-steps", "2", "--image-weights", env["ckpt"]])
    assert again.exit_code == 0, again.output
    assert "(--image-weights ignored)" in again.stderr
