"""Generation and sharding on Ray (a local Ray here) and shards straight to fsspec storage:
the same bytes as a local run, failures recorded, a killed worker survived, uploads ordered."""

import filecmp
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vipcdata.executors import Executor, map_objects
from vipcdata.generation import generate as gen_module
from vipcdata.generation.generate import (
    GenerateConfig,
    generate,
    mesh_tasks,
    procedural_tasks,
)
from vipcdata.generation.meshes import find_meshes
from vipcdata.storage.shards import ShardConfig, shard_tree

ray = pytest.importorskip("ray")

CFG = GenerateConfig(views=3, size=48, points=128)
SPEC = [("airplane", 2), ("chair", 2)]


def same_trees(a: Path, b: Path) -> bool:
    """Every file of both trees present in both with the same bytes."""
    files = {p.relative_to(a) for p in a.rglob("*") if p.is_file()}
    assert files == {p.relative_to(b) for p in b.rglob("*") if p.is_file()}
    return all(filecmp.cmp(a / f, b / f, shallow=False) for f in files)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield Executor(kind="ray")
    ray.shutdown()


@pytest.fixture(scope="module")
def local_tree(tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "tree"
    generate(procedural_tasks(SPEC, 0), out, CFG, workers=2, progress=False, log=lambda m: None)
    return out


def _square(x):
    return x * x


def test_map_objects_ordered_and_unordered(local_ray):
    args = list(range(9))
    for executor in (Executor(), Executor(workers=2), local_ray):
        assert list(map_objects(_square, args, executor, ordered=True)) == [a * a for a in args]
        assert sorted(map_objects(_square, args, executor, ordered=False)) == \
            [a * a for a in args]


def test_ray_generation_is_byte_identical_and_never_renders_in_the_driver(
        local_ray, local_tree, tmp_path, monkeypatch):
    def no_gl_here(*args, **kwargs):
        raise AssertionError("a GL context was made in the driver")

    # Every render goes through the process's _renderer(): in the driver it fails, the
    # workers import their own copy of the module.
    monkeypatch.setattr(gen_module, "_renderer", no_gl_here)
    out = tmp_path / "tree"
    summary = generate(procedural_tasks(SPEC, 0), out, CFG, progress=False,
                       log=lambda m: None, executor=local_ray)
    assert summary.done == 4 and summary.failed == 0
    assert same_trees(local_tree, out)
    again = generate(procedural_tasks(SPEC, 0), out, CFG, progress=False, log=lambda m: None,
                     executor=local_ray)
    assert again.skipped == 4 and again.done == 0  # resumable


def test_ray_records_a_bad_mesh_and_goes_on(local_ray, tmp_path):
    import trimesh

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box().export(meshes / "good.ply")
    (meshes / "bad.obj").write_bytes(b"\x00\x01binary garbage\xff" * 20)
    out = tmp_path / "tree"
    summary = generate(mesh_tasks(find_meshes(str(meshes), "chair")), out, CFG, progress=False,
                       log=lambda m: None, executor=local_ray)
    assert summary.done == 1 and summary.failed == 1
    failures = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    assert len(failures) == 1 and "bad.obj" in failures[0]["reason"]
    assert "not a valid OBJ" in failures[0]["reason"] or "binary" in failures[0]["reason"]


def test_ray_shards_are_byte_identical(local_ray, local_tree, tmp_path):
    cfg = ShardConfig(formats=("webdataset", "hdf5"), maxcount=1)
    shard_tree(local_tree, tmp_path / "local", cfg, workers=2, progress=False, log=lambda m: None)
    shard_tree(local_tree, tmp_path / "ray", cfg, progress=False, log=lambda m: None,
               executor=local_ray)
    assert same_trees(tmp_path / "local", tmp_path / "ray")


def test_shards_to_fsspec_urls_upload_each_shard_then_the_manifest(local_tree, tmp_path,
                                                                   monkeypatch):
    import fsspec
    from fsspec.implementations.memory import MemoryFileSystem

    cfg = ShardConfig(maxcount=1)
    shard_tree(local_tree, tmp_path / "local", cfg, progress=False, log=lambda m: None)
    sent = []
    real_put = MemoryFileSystem.put_file

    def spy(self, lpath, rpath, *args, **kwargs):
        sent.append(Path(rpath).name)
        return real_put(self, lpath, rpath, *args, **kwargs)

    monkeypatch.setattr(MemoryFileSystem, "put_file", spy)
    url = "memory://vipc-test/shards"
    shard_tree(local_tree, url, cfg, progress=False, log=lambda m: None,
               staging=tmp_path / "staging")
    fs = fsspec.filesystem("memory")
    local_files = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert sorted(Path(p).name for p in fs.ls("/vipc-test/shards", detail=False)) == local_files
    for name in local_files:
        assert fs.cat(f"/vipc-test/shards/{name}") == (tmp_path / "local" / name).read_bytes()
    for split in ("train", "test"):  # each manifest after every shard it lists
        shards = [i for i, n in enumerate(sent) if n.startswith(f"{split}-")]
        assert shards and sent.index(f"{split}.json") > max(shards)
    sent.clear()
    shard_tree(local_tree, url, cfg, progress=False, log=lambda m: None,
               staging=tmp_path / "staging")  # a rerun: nothing but the commits again
    assert all(not n.endswith(".tar") for n in sent)
    # file:// lands as a readable shard folder.
    from vipcdata.loaders import ShardStream, StreamConfig

    shard_tree(local_tree, f"file://{tmp_path / 'published'}", cfg, progress=False,
               log=lambda m: None, staging=tmp_path / "staging2")
    assert same_trees(tmp_path / "local", tmp_path / "published")
    batch = next(iter(ShardStream(tmp_path / "published" / "train.json",
                                  StreamConfig(batch_size=2))))
    assert batch["partial"].shape[0] == 2


def test_cli_ray_run_survives_a_killed_worker(tmp_path):
    """A Ray worker killed in the middle of an object: Ray retries the task, the run finishes,
    and the tree equals a local run's (a killed commit leaves at most its private folder under
    .work, which the next run clears)."""
    args = ["--procedural", "airplane:2,chair:1", "--views", "24", "--size", "96",
            "--points", "256", "--no-progress"]
    local = tmp_path / "local"
    subprocess.run([sys.executable, "-m", "vipcdata.cli", "generate", *args, "--out",
                    str(local), "--workers", "2"], check=True, capture_output=True)
    out = tmp_path / "ray"
    proc = subprocess.Popen([sys.executable, "-m", "vipcdata.cli", "generate", *args, "--out",
                             str(out), "--executor", "ray"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    killed, deadline = None, time.time() + 120
    while killed is None and proc.poll() is None and time.time() < deadline:
        ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
        busy = [int(line.split()[0]) for line in ps.splitlines() if "ray::run_task" in line]
        if busy:
            killed = busy[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    output, _ = proc.communicate(timeout=300)
    assert killed is not None, f"no busy Ray worker was seen to kill:\n{output}"
    assert proc.returncode == 0 and "done 3" in output and "failed 0" in output, output
    files = {p.relative_to(local) for p in local.rglob("*") if p.is_file()}
    assert files == {p.relative_to(out) for p in out.rglob("*")
                     if p.is_file() and p.relative_to(out).parts[0] != ".work"}
    assert all(filecmp.cmp(local / f, out / f, shallow=False) for f in files)


def test_cli_shard_on_ray_to_a_url_and_bad_outputs(local_ray, local_tree, tmp_path):
    import fsspec
    from click.testing import CliRunner

    from vipcdata.cli import main as vipc

    res = CliRunner().invoke(vipc, ["shard", "--src", str(local_tree), "--out",
                                    "memory://vipc-cli/shards", "--staging",
                                    str(tmp_path / "st"), "--executor", "ray",
                                    "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "executor: ray, 1 node, 2 CPUs" in res.output
    fs = fsspec.filesystem("memory")
    assert fs.exists("/vipc-cli/shards/train.json") and fs.exists("/vipc-cli/shards/test.json")
    res = CliRunner().invoke(vipc, ["shard", "--src", str(local_tree), "--out",
                                    str(tmp_path / "o"), "--staging", str(tmp_path / "st2")])
    assert res.exit_code == 2 and "--staging is for an fsspec URL" in res.output
    res = CliRunner().invoke(vipc, ["shard", "--src", str(local_tree), "--out",
                                    "nosuchproto://x/y"])
    assert res.exit_code == 2 and "nosuchproto://x/y: cannot open this location" in res.output
