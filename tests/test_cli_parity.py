"""Both CLIs: an option that one command has is on its siblings too when it means the same
there (progress bars, workers and executors, how shards are read), and it works."""

import numpy as np
import pytest
from click.testing import CliRunner

from vipcdata import layout
from vipcdata.cli import main as vipc
from vipcdata.storage.shards import ShardConfig, shard_tree
from xmfnet.cli import main as xmf


def options(cli, command: str) -> set[str]:
    # secondary_opts: the off side of a --x/--no-x switch
    return {opt for p in cli.commands[command].params
            for opt in (*getattr(p, "opts", ()), *getattr(p, "secondary_opts", ()))
            if opt.startswith("--")}


# Commands that run long work behind a progress bar, and the options that siblings share.
PROGRESS = [(vipc, "generate"), (vipc, "shard"), (vipc, "repair-pickles"), (xmf, "train"),
            (xmf, "eval")]
SIBLINGS = [
    # Trees and shards are made by processes on this machine or on Ray, alike.
    (vipc, ("generate", "shard"), {"--workers", "--seed", "--no-progress", "--executor",
                                   "--ray-address", "--ray-cpus-per-task"}),
    # Both read shards the same ways, with the same pairing and image perturbations.
    (xmf, ("train", "eval"), {"--shards", "--split", "--categories", "--pairing", "--batch-size",
                              "--workers", "--seed", "--device", "--progress", "--no-progress",
                              "--realism",
                              "--backgrounds-dir", "--on-corrupt", "--cache-dir", "--cache-size",
                              "--sensor"}),
]
# Options of training alone, by design: evaluation scores fixed data (the generation's sensor
# noise, no training loss, the precision the network has).
TRAIN_ONLY = {"--val-shards", "--val-split", "--val-every", "--mode", "--preset", "--unimodal", "--init-from",
              "--recipe", "--epochs", "--lr", "--milestones", "--dcd-weight", "--fscore-weight",
              "--fscore-softness", "--init",
              "--steps-per-epoch", "--max-steps", "--resume", "--no-resume", "--allow-changes", "--amp",
              "--image-weights", "--save-every", "--checkpoint-every", "--silhouette-source",
              "--sensor-noise"}


@pytest.mark.parametrize("cli, command", PROGRESS, ids=[c for _, c in PROGRESS])
def test_long_commands_take_no_progress(cli, command):
    assert "--no-progress" in options(cli, command)


@pytest.mark.parametrize("cli, commands, shared", SIBLINGS, ids=["generate-shard", "train-eval"])
def test_siblings_share_their_common_options(cli, commands, shared):
    for command in commands:
        assert shared <= options(cli, command), (command, sorted(shared - options(cli, command)))
    if commands == ("train", "eval"):
        train, evaluate = options(xmf, "train"), options(xmf, "eval")
        assert train - evaluate - {"--out"} == TRAIN_ONLY


def test_repair_pickles_no_progress_hides_the_bar(tmp_path):
    for sub in (layout.PARTIAL_DIR, layout.GT_DIR):
        d = tmp_path / sub / "03001627" / "m"
        d.mkdir(parents=True)
        (d / "00.dat").write_bytes(layout.dat_bytes(np.zeros((4, 3), np.float32)))
    shown = CliRunner().invoke(vipc, ["repair-pickles", str(tmp_path)])
    quiet = CliRunner().invoke(vipc, ["repair-pickles", str(tmp_path), "--no-progress"])
    assert shown.exit_code == quiet.exit_code == 0, (shown.output, quiet.output)
    assert "repair:" in shown.stderr and "repair:" not in quiet.stderr


@pytest.mark.slow
def test_eval_no_progress_hides_the_bar(cli_tree, tmp_path):
    shard_tree(cli_tree, tmp_path / "shards", ShardConfig(image_size=0), workers=1,
               progress=False, log=lambda m: None)
    run = tmp_path / "run"
    res = CliRunner().invoke(xmf, ["train", "--shards", str(tmp_path / "shards"), "--out",
                                   str(run), "--preset", "small", "--epochs", "1",
                                   "--max-steps", "1", "--batch-size", "4", "--workers", "0",
                                   "--no-progress"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    args = ["eval", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards",
            str(tmp_path / "shards"), "--split", "test", "--workers", "0"]
    shown = CliRunner().invoke(xmf, args + ["--out", str(tmp_path / "a")])
    quiet = CliRunner().invoke(xmf, args + ["--out", str(tmp_path / "b"), "--no-progress"])
    assert shown.exit_code == quiet.exit_code == 0, (shown.output, quiet.output)
    assert "eval:" in shown.stderr and "eval:" not in quiet.stderr
    assert "CD x1e3" in quiet.output
