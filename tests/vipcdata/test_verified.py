"""Local shards hashed once per machine and file version (vipcdata.storage.verified): records that
other processes find, racy versions not trusted, a changed file hashed again and caught, the
shards `vipc shard` wrote recorded from its own digest."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # helper modules by bare name

from _shards_data import OURS_SHARDS, corrupt, ours_shards, ours_tree  # noqa: F401

from vipcdata.storage import verified
from vipcdata.storage.errors import ShardError
from vipcdata.storage.fetch import open_shard
from vipcdata.storage.manifest import read_manifest
from vipcdata.storage.shards import shard_tree
from vipcdata.storage.tar_reader import iter_tar

ROOT = Path(__file__).resolve().parents[2]

# Another process opening a shard: prints [whether it hashed, "ok" or the ShardError's line]
CHILD = """
import json, sys
from vipcdata.storage import verified
from vipcdata.storage.errors import ShardError
from vipcdata.storage.fetch import open_shard
from vipcdata.storage.tar_reader import iter_tar
verified.RACY_SECONDS = float(sys.argv[4])
r = open_shard(sys.argv[1], int(sys.argv[2]), sys.argv[3])
hashed = r.hashes
try:
    for _ in iter_tar(r, sys.argv[1]):
        pass
    r.finish()
    out = "ok"
except ShardError as e:
    out = str(e)
print(json.dumps([hashed, out]))
"""


def read(path, rec) -> tuple[bool, str]:
    """(hashed, "ok" or the error) of one read of the shard at ``path`` in this process."""
    r = open_shard(str(path), rec["bytes"], rec["sha256"])
    try:
        for _ in iter_tar(r, str(path)):
            pass
        r.finish()
        return r.hashes, "ok"
    except ShardError as e:
        return r.hashes, str(e)
    finally:
        r.close()


def read_in_child(path, rec, racy: float = 0.0, records=None) -> tuple[bool, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    if records is not None:
        env[verified.ENV] = str(records)
    out = subprocess.run([sys.executable, "-c", CHILD, str(path), str(rec["bytes"]),
                          rec["sha256"], str(racy)], env=env, capture_output=True, text=True,
                         check=True)
    return tuple(json.loads(out.stdout))


@pytest.fixture
def shard(ours_shards, tmp_path, monkeypatch):
    """(a fresh copy of the first train shard, its manifest record), records in tmp_path."""
    monkeypatch.setenv(verified.ENV, str(tmp_path / "records"))
    verified.forget_all()
    rec = read_manifest(ours_shards / "train.json")["shardlist"][0]
    path = tmp_path / rec["url"]
    shutil.copyfile(ours_shards / rec["url"], path)
    yield path, rec
    verified.forget_all()


def test_a_verified_file_is_not_hashed_again_here_or_by_another_process(shard, tmp_path, monkeypatch):
    path, rec = shard
    monkeypatch.setattr(verified, "RACY_SECONDS", 0.0)
    assert read(path, rec) == (True, "ok")
    assert read(path, rec) == (False, "ok")
    assert read_in_child(path, rec) == (False, "ok")
    # the records are where the environment says: another folder knows nothing
    assert read_in_child(path, rec, records=tmp_path / "elsewhere") == (True, "ok")


def test_a_file_changed_after_its_verified_read_is_hashed_again_and_caught(shard, monkeypatch):
    path, rec = shard
    monkeypatch.setattr(verified, "RACY_SECONDS", 0.0)
    assert read(path, rec) == (True, "ok")
    time.sleep(0.01)  # past the filesystem's timestamp tick
    corrupt(path)
    hashed, error = read_in_child(path, rec)
    assert hashed and f"{path}: corrupt (sha256" in error
    hashed, error = read(path, rec)
    assert hashed and "corrupt" in error


def test_a_racy_version_is_not_trusted(shard):
    """Just written (its change time within RACY_SECONDS of the read): verified but not recorded,
    so a change in the same clock tick cannot hide; another process hashes it again."""
    path, rec = shard
    assert verified.RACY_SECONDS >= 1
    assert read(path, rec) == (True, "ok")
    assert not list((path.parent / "records").rglob("*"))
    assert read_in_child(path, rec, racy=verified.RACY_SECONDS) == (True, "ok")


def test_records_off_keeps_them_in_the_process(shard, tmp_path, monkeypatch):
    path, rec = shard
    monkeypatch.setattr(verified, "RACY_SECONDS", 0.0)
    monkeypatch.setenv(verified.ENV, "off")
    assert read(path, rec) == (True, "ok")
    assert read(path, rec) == (False, "ok")
    assert read_in_child(path, rec, records="off") == (True, "ok")
    assert not (tmp_path / "records").exists()


def test_vipc_shard_records_the_shards_it_wrote(ours_tree, tmp_path, monkeypatch):
    monkeypatch.setenv(verified.ENV, str(tmp_path / "records"))
    monkeypatch.setattr(verified, "RACY_SECONDS", 0.0)
    verified.forget_all()
    shard_tree(ours_tree, tmp_path / "s", OURS_SHARDS, progress=False, log=lambda m: None)
    recs = read_manifest(tmp_path / "s" / "train.json")["shardlist"]
    assert len(recs) == 6
    for rec in recs:
        assert read_in_child(tmp_path / "s" / rec["url"], rec) == (False, "ok")
    # shards written within the margin of the run's end are racy: not recorded (a margin of an
    # hour makes every shard racy, whatever the machine's speed)
    monkeypatch.setattr(verified, "RACY_SECONDS", 3600.0)
    shard_tree(ours_tree, tmp_path / "t", OURS_SHARDS, progress=False, log=lambda m: None)
    for rec in read_manifest(tmp_path / "t" / "train.json")["shardlist"]:
        assert read_in_child(tmp_path / "t" / rec["url"], rec) == (True, "ok")
