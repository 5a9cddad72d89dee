"""`xmfnet train / eval --shards URL`: manifests over HTTP (a real http.server on 127.0.0.1),
--on-corrupt fail|skip, --cache-dir, and the --shards errors for paths that do not exist."""

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent / "vipcdata"))  # helper modules by bare name

from _http import ShardServer

from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import ShardConfig, shard_tree
from xmfnet.cli import main as xmf

TRAIN = ["--preset", "small", "--batch-size", "4", "--no-progress"]


@pytest.fixture(scope="module")
def shards(cli_tree, tmp_path_factory):
    root = tmp_path_factory.mktemp("xmf_remote")
    shard_tree(cli_tree, root / "shards", ShardConfig(image_size=0, maxcount=1), workers=1,
               progress=False, log=lambda m: None)
    return root / "shards"


def invoke(args):
    return CliRunner().invoke(xmf, [str(a) for a in args])


def records(run, kind):
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
            if r["kind"] == kind]


def test_train_and_eval_from_a_manifest_over_http(shards, tmp_path):
    with ShardServer(shards) as server:
        run = tmp_path / "run"
        res = invoke(["train", "--shards", f"{server.url}/train.json", "--val-shards",
                      f"{server.url}/", "--out", run, "--epochs", "1", "--workers", "2",
                      *TRAIN])
        assert res.exit_code == 0, res.output
        assert records(run, "epoch")[0]["val_pairs"] == \
            read_manifest(shards / "test.json")["pairs"]
        ckpt = run / "checkpoints" / "last.pt"
        res = invoke(["eval", "--checkpoint", ckpt, "--shards", server.url, "--out",
                      tmp_path / "remote", "--workers", "0"])
        assert res.exit_code == 0, res.output
    res = invoke(["eval", "--checkpoint", ckpt, "--shards", shards, "--out", tmp_path / "local",
                  "--workers", "0"])
    assert res.exit_code == 0, res.output
    remote = json.loads((tmp_path / "remote" / "metrics.json").read_text())
    local = json.loads((tmp_path / "local" / "metrics.json").read_text())
    assert remote == local


def test_shards_that_do_not_exist_are_named(shards, tmp_path):
    """A mistyped folder (no .json) is a path that does not exist, not a shard URL."""
    res = invoke(["train", "--shards", shards, "--out", tmp_path / "ok", "--epochs", "1",
                  "--workers", "0", "--max-steps", "1", *TRAIN])
    assert res.exit_code == 0, res.output
    ckpt_args = ["--checkpoint", tmp_path / "ok" / "checkpoints" / "last.pt", "--workers", "0"]
    typo = tmp_path / "shardz"
    for args in (["train", "--shards", typo, "--out", tmp_path / "r", *TRAIN],
                 ["train", "--shards", shards, "--val-shards", typo, "--out", tmp_path / "r",
                  *TRAIN]):
        res = invoke(args)
        assert res.exit_code == 2, res.output
        assert f"{typo} does not exist" in res.output and "--steps-per-epoch" not in res.output
    res = invoke(["eval", "--shards", typo, *ckpt_args])
    assert res.exit_code == 2 and f"{typo} does not exist" in res.output
    res = invoke(["eval", "--shards", f"{shards}/test-{{000000..000001}}.tar", *ckpt_args])
    assert res.exit_code == 2 and "needs the counts of the manifest" in res.output
    assert "--steps-per-epoch" not in res.output


def corrupt(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = np.random.default_rng(0).bytes(64)
    path.write_bytes(bytes(data))


def test_a_corrupt_shard_stops_with_one_line_and_leaves_the_checkpoint(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    run = tmp_path / "run"
    res = invoke(["train", "--shards", copy, "--out", run, "--epochs", "1", "--workers", "0",
                  *TRAIN])
    assert res.exit_code == 0, res.output
    last = run / "checkpoints" / "last.pt"
    before = last.read_bytes()
    corrupt(copy / "train-000002.tar")
    with ShardServer(copy) as server:
        for where in (copy, f"{server.url}/train.json"):
            res = invoke(["train", "--shards", where, "--out", run, "--epochs", "2",
                          "--workers", "2", *TRAIN])
            assert res.exit_code == 1, res.output
            lines = [ln for ln in res.output.splitlines() if ln.startswith("Error")]
            assert len(lines) == 1 and "Traceback" not in res.output
            assert "train-000002.tar: corrupt (sha256" in lines[0]
            assert last.read_bytes() == before


def test_skip_goes_on_and_records_the_loss(shards, tmp_path):
    copy = tmp_path / "shards"
    shutil.copytree(shards, copy)
    corrupt(copy / "train-000001.tar")
    lost = read_manifest(copy / "train.json")["shardlist"][1]["pairs"]
    with ShardServer(copy) as server:
        run = tmp_path / "run"
        res = invoke(["train", "--shards", f"{server.url}/train.json", "--out", run,
                      "--epochs", "2", "--workers", "0", "--on-corrupt", "skip",
                      "--cache-dir", tmp_path / "cache", *TRAIN])
        assert res.exit_code == 0, res.output
    skipped = records(run, "skipped_shard")
    assert [r["epoch"] for r in skipped] == [1, 2]
    for r in skipped:
        assert r["shard"] == f"{server.url}/train-000001.tar" and r["pairs_lost"] == lost
        assert "sha256" in r["reason"]
    warned = [ln for ln in res.output.splitlines() if "skipped shard" in ln]
    assert len(warned) == 2 and "train-000001.tar: corrupt (sha256" in warned[0]
    good = len(read_manifest(copy / "train.json")["shardlist"]) - 1
    assert len(list((tmp_path / "cache").glob("*.tar"))) == good  # the bad one is never kept
