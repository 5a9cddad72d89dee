"""The bundled pretrained weights: cards match files, weights load strictly and still compute what
they computed when bundled, and the pretraining data shares no object with the demo's or the tests'."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from vipcdata import layout
from vipcdata.generation import procedural
from vipcdata.generation.generate import object_rng, procedural_tasks
from xmfnet import pretrained
from xmfnet.checkpoints import CheckpointError, read_checkpoint
from xmfnet.config import XMFnetConfig, get_config
from xmfnet.inference import load_model
from xmfnet.nn import XMFnet
from tool_loader import load_tool

ROOT = Path(__file__).resolve().parents[2]
BUNDLED = pretrained.names()


def _pretrain_tool():
    return load_tool("pretrain/pretrain.py")


def test_the_supervised_model_is_bundled():
    assert "procedural-small-2048in" in BUNDLED


@pytest.mark.parametrize("name", BUNDLED)
def test_card_matches_weights_and_network(name):
    card = pretrained.card(name)
    assert card["name"] == name
    assert card["sha256"] == hashlib.sha256(pretrained.weights_path(name).read_bytes()).hexdigest()
    obj = read_checkpoint(pretrained.weights_path(name))
    config = XMFnetConfig.from_dict(obj["model_config"])
    # the network of the card's preset, in the card's mode, 2048 points in and out
    preset = card["preset"] if card["mode"] == "supervised" else f"{card['preset']}-weak"
    assert config == get_config(preset)
    assert config.num_points == 2048 and config.output_points == 2048
    XMFnet(config).load_state_dict(obj["model"], strict=True)
    assert card["step"] == obj["step"] > 0


@pytest.mark.parametrize("name", BUNDLED)
def test_trained_on_names_the_split_its_card_was_scored_on(name):
    # tools/demo/demo.sh evaluates each bundled model on the test split trained_on names
    expected = {"open": "open-test", "procedural": "demo-test"}[pretrained.trained_on(name)]
    assert expected in pretrained.card(name)["eval"]
    assert name.startswith(pretrained.trained_on(name) + "-")


@pytest.mark.parametrize("name", BUNDLED)
def test_forward_on_the_probe_equals_the_stored_output(name):
    model = load_model(name)  # by name, as xmfnet eval / complete take it
    partial, image = pretrained.probe_input(model.config)
    with torch.no_grad():
        out = model(partial, image)
    stored = torch.from_numpy(np.load(pretrained.probe_path(name)))
    assert out.shape == stored.shape == (1, 2048, 3)
    torch.testing.assert_close(out, stored, atol=2e-5, rtol=0)


def test_unknown_name_is_one_error_naming_it_and_the_bundled_ones():
    with pytest.raises(CheckpointError, match=r"no-such-model: no such file, nor a bundled model \(bundled: "
                                              + re.escape(BUNDLED[0])):
        load_model("no-such-model")


def _seeds_in_sources() -> set[int]:
    """Every procedural seed the demo and the tests use (``seed=N`` / ``--seed N``)."""
    seeds = set()
    for path in [*(ROOT / "tests").rglob("*.py"), ROOT / "tools" / "demo" / "demo.sh",
                 ROOT / "tools" / "studies" / "reproduce.py"]:
        if path.name == Path(__file__).name:
            continue
        seeds |= {int(s) for s in re.findall(r"seed[= ]+(\d+)", path.read_text())}
    return seeds


def test_pretraining_seeds_are_disjoint_from_the_demo_and_tests():
    tool = _pretrain_tool()
    used = _seeds_in_sources()
    assert 0 in used and tool.DEMO_SEED == 0  # the scan sees the demo's seed
    assert tool.PRETRAIN_SEED not in used and tool.UNTUNED_SEED not in used
    assert tool.PRETRAIN_SEED != tool.UNTUNED_SEED
    # object names hold their seed, so trees of different seeds share no key
    pre = {t.key for t in procedural_tasks([(c, tool.OBJECTS) for c in layout.BENCHMARK_CATEGORIES], tool.PRETRAIN_SEED)}
    demo = {t.key for t in procedural_tasks([(c, tool.DEMO_OBJECTS) for c in layout.BENCHMARK_CATEGORIES], tool.DEMO_SEED)}
    assert len(pre) == 8 * tool.OBJECTS and not pre & demo


def _shape_points(category: str, seed: int, index: int) -> np.ndarray:
    """(512, 3) points on the procedural shape, unit-sphere normalised (the generator's frame)."""
    task = procedural_tasks([(category, index + 1)], seed)[index]
    mesh = trimesh.util.concatenate(procedural.build(category, object_rng(seed, task.key, "shape")))
    pts, _ = trimesh.sample.sample_surface(mesh, 512, seed=0)
    pts = pts - mesh.bounds.mean(0)
    return pts / np.linalg.norm(pts, axis=1).max()


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    return float(d.min(1).mean() + d.min(0).mean())


@pytest.mark.slow
def test_no_pretraining_shape_duplicates_a_demo_test_shape():
    tool = _pretrain_tool()
    keys = procedural_tasks([(c, tool.DEMO_OBJECTS) for c in layout.BENCHMARK_CATEGORIES], tool.DEMO_SEED)
    _, test_keys = layout.split_objects([t.key for t in keys], 0.8, tool.DEMO_SEED)
    index = {t.key: t.index for t in keys}
    for key in test_keys[::2]:  # one test object per category
        cat = layout.CATEGORY_NAMES[key.synset]
        shape = _shape_points(cat, tool.DEMO_SEED, index[key])
        same = _chamfer(shape, _shape_points(cat, tool.DEMO_SEED, index[key]))
        nearest = min(_chamfer(shape, _shape_points(cat, tool.PRETRAIN_SEED, i)) for i in range(tool.OBJECTS))
        # a duplicate would score like the shape against itself (same points: 0)
        assert same == 0.0 and nearest > 1e-3, (key, nearest)


@pytest.fixture(scope="module")
def tiny_shards(tmp_path_factory):
    from vipcdata.generation.generate import GenerateConfig, generate
    from vipcdata.storage.shards import ShardConfig, shard_tree

    root = tmp_path_factory.mktemp("pretrained_cli")
    generate(procedural_tasks([("chair", 2), ("airplane", 2)], seed=3), root / "data",
             GenerateConfig(views=2, size=64, points=2048), progress=False, log=lambda m: None)
    shard_tree(root / "data", root / "shards", ShardConfig(image_size=0), workers=1, progress=False,
               log=lambda m: None)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("name", BUNDLED)
def test_eval_and_complete_take_a_bundled_name(name, tiny_shards, tmp_path):
    from click.testing import CliRunner

    from xmfnet.cli import main as xmf

    result = CliRunner().invoke(xmf, ["eval", "--checkpoint", name, "--shards", str(tiny_shards / "shards"),
                                      "--split", "train", "--workers", "0", "--out", str(tmp_path / "eval")])
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert summary["overall"]["n"] > 0 and 0 < summary["mean"]["fscore"] <= 1
    view = next((tiny_shards / "data" / "ShapeNetViPC-Partial").rglob("00.dat"))
    cloud = layout.read_dat(view)
    trimesh.PointCloud(cloud).export(tmp_path / "partial.ply")
    image = next(p for p in (tiny_shards / "data" / "ShapeNetViPC-View").rglob("00.png") if p.parent.name == "rendering")
    result = CliRunner().invoke(xmf, ["complete", "--checkpoint", name, "--partial", str(tmp_path / "partial.ply"),
                                      "--image", str(image), "--out", str(tmp_path / "done.ply")])
    assert result.exit_code == 0, result.output
    assert len(trimesh.load(tmp_path / "done.ply").vertices) == 2048


def test_mixed_tree_links_both_trees_and_shards_only_the_listed_objects(tmp_path):
    """The "open-mix" data: one tree of hard links over two trees, sharded from one train list."""
    from vipcdata.generation.generate import GenerateConfig, generate
    from vipcdata.storage.shards import ShardConfig, shard_tree
    from vipcdata.storage.tree import SplitSpec

    tool = _pretrain_tool()
    cfg = GenerateConfig(views=2, size=32, points=256)
    for seed, tree in ((5, "a"), (6, "b")):
        generate(procedural_tasks([("chair", 2)], seed=seed), tmp_path / tree, cfg, progress=False,
                 log=lambda m: None)
    tool.link_trees(tmp_path / "mix", [tmp_path / "a", tmp_path / "b"])
    tool.link_trees(tmp_path / "mix", [tmp_path / "a"])  # a rerun links nothing twice
    a_lines = (tmp_path / "a" / "train_list.txt").read_text().splitlines()
    a_lines += (tmp_path / "a" / "test_list.txt").read_text().splitlines()
    b_lines = (tmp_path / "b" / "train_list.txt").read_text().splitlines()
    listed = [a_lines[0]] + b_lines  # one of a's objects and b's train objects
    (tmp_path / "mix" / "train_list.txt").write_text("\n".join(listed) + "\n")
    shard_tree(tmp_path / "mix", tmp_path / "shards", ShardConfig(
        image_size=0, split=SplitSpec(lists=(("train", str(tmp_path / "mix" / "train_list.txt")),))),
        progress=False, log=lambda m: None)
    manifest = json.loads((tmp_path / "shards" / "train.json").read_text())
    objects = {tuple(line.split(";")[:2]) for line in listed}
    assert manifest["samples"] == len(objects) and manifest["pairs"] == len(listed)
    for file in (tmp_path / "a").rglob("*"):
        if file.is_file() and "ShapeNetViPC" in str(file):  # the same bytes, not copies
            assert (tmp_path / "mix" / file.relative_to(tmp_path / "a")).samefile(file)
    # an object both trees hold with other bytes is refused, naming it
    clash = next((tmp_path / "b").glob("ShapeNetViPC-GT/*/*/*"))
    twin = tmp_path / "c" / clash.relative_to(tmp_path / "b")
    twin.parent.mkdir(parents=True)
    twin.write_bytes(b"other bytes")
    with pytest.raises(SystemExit, match=clash.parent.name):
        tool.link_trees(tmp_path / "mix", [tmp_path / "c"])
