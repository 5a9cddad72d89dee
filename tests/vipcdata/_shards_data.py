"""Test data for the shard / loader / augment tests, built once per session and cached here.

* ``ours``: a generated tree (9 objects, 4 views, 64 px, 256 points) and its shards with one
  object per shard, so 6 train shards: uneven over 2 ranks x 2 workers.
* ``release``: a public-release-like tree made from a generated 137 px tree: no cameras.json, no
  silhouettes, 137x137 RGBA images, partials of varying sizes, clouds at 3D-R2N2 scale, fov 25 in
  the metadata (as in the release), ``/``-separated lists without a final newline, split over
  (object, view) pairs like the reference lists.

Each is sharded in the planar image layout (``ours_shards``, ``release_shards``) and, on demand,
in the other layouts (``layout_shards``).
"""

from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vipcdata import layout
from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks
from vipcdata.storage.shards import ShardConfig, shard_tree
from vipcdata.storage.tree import SplitSpec

OURS_CFG = GenerateConfig(views=4, size=64, points=256)
OURS_SPEC = [("airplane", 4), ("chair", 3), ("car", 2)]
RELEASE_CFG = GenerateConfig(views=4, size=137, points=256)
OURS_SHARDS = ShardConfig(formats=("webdataset", "hdf5"), maxcount=1, image_size=0)
RELEASE_SPLIT = SplitSpec(lists=(("train", "train_list2.txt"), ("test", "test_list2.txt")))
RELEASE_SHARDS = ShardConfig(formats=("webdataset", "hdf5"), maxcount=2, split=RELEASE_SPLIT)
# The image layouts but planar (the default): the options that select them. Raw images are for
# WebDataset shards only (HDF5 keeps PNG).
LAYOUT_OPTIONS = {"raw": dict(formats=("webdataset",), image_format="raw"),
                  "standard": dict(image_layout="standard")}

_cache: dict[str, Path] = {}


def quiet(_msg):
    pass


def corrupt(path: Path, seed: int = 0) -> None:
    """64 random bytes written into the middle of the file, its size unchanged."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = np.random.default_rng(seed).bytes(64)
    path.write_bytes(bytes(data))


def make_ours(root: Path) -> Path:
    generate(procedural_tasks(OURS_SPEC, seed=0), root, OURS_CFG, workers=1, progress=False,
             log=quiet)
    return root


def shard(src: Path, out: Path, cfg: ShardConfig = OURS_SHARDS, workers: int = 1):
    return shard_tree(src, out, cfg, workers=workers, progress=False, log=quiet)


def make_release(root: Path, work: Path, seed: int = 0) -> Path:
    """Rewrite a generated 137 px tree the way the public release stores it."""
    gen = work / "generated137"
    generate(procedural_tasks([("airplane", 2), ("chair", 2)], seed=1), gen, RELEASE_CFG,
             workers=1, progress=False, log=quiet)
    rng = np.random.default_rng(seed)
    scale = 1.75 / RELEASE_CFG.sampling.max_distance()  # 3D-R2N2 units: distance = ratio * 1.75
    items = []
    for key in layout.complete_objects(gen):
        for tree in (layout.PARTIAL_DIR, layout.GT_DIR):
            key.dir(root, tree).mkdir(parents=True)
        rdir = layout.rendering_dir(root, key)
        rdir.mkdir(parents=True)
        lines = layout.read_rendering_metadata(layout.rendering_dir(gen, key) /
                                               "rendering_metadata.txt")
        for v, (az, el, inplane, ratio, _fov) in enumerate(lines):
            part = layout.read_dat(layout.partial_path(gen, key, v))
            keep = rng.choice(len(part), int(rng.integers(60, len(part))), replace=False)
            layout.partial_path(root, key, v).write_bytes(layout.dat_bytes(part[keep] * scale))
            gt = layout.read_dat(layout.gt_path(gen, key, v))
            layout.gt_path(root, key, v).write_bytes(layout.dat_bytes(gt * scale))
            shutil.copy(layout.image_path(gen, key, v), layout.image_path(root, key, v))
            items.append(f"{key.synset}/{key.model}/{v:02d}")
        (rdir / "rendering_metadata.txt").write_text("".join(
            f"{az} {el} {inplane} {ratio} 25\n" for az, el, inplane, ratio, _ in lines))
        (rdir / "renderings.txt").write_text("".join(f"{v:02d}.png\n" for v in range(len(lines))))
    order = rng.permutation(len(items))
    cut = int(0.75 * len(items))
    for name, idx in (("train_list2.txt", order[:cut]), ("test_list2.txt", order[cut:])):
        (root / name).write_text("\n".join(items[i] for i in sorted(idx)))  # no final newline
    return root


def cached(name: str, factory, build):
    if name not in _cache:
        _cache[name] = build(factory.mktemp(name))
    return _cache[name]


@pytest.fixture(scope="session")
def ours_tree(tmp_path_factory) -> Path:
    return cached("ours_tree", tmp_path_factory, make_ours)


@pytest.fixture(scope="session")
def ours_shards(tmp_path_factory, ours_tree) -> Path:
    def build(out):
        shard(ours_tree, out)
        return out
    return cached("ours_shards", tmp_path_factory, build)


@pytest.fixture(scope="session")
def release_tree(tmp_path_factory) -> Path:
    return cached("release_tree", tmp_path_factory,
                  lambda root: make_release(root / "tree", root))


@pytest.fixture(scope="session")
def release_shards(tmp_path_factory, release_tree) -> Path:
    def build(out):
        shard(release_tree, out, RELEASE_SHARDS)
        return out
    return cached("release_shards", tmp_path_factory, build)


def layout_config(layout: str, data: str = "ours") -> ShardConfig:
    """The shard options of ``data`` ("ours" | "release") in an image layout (LAYOUT_OPTIONS)."""
    return replace(OURS_SHARDS if data == "ours" else RELEASE_SHARDS, **LAYOUT_OPTIONS[layout])


@pytest.fixture
def layout_shards(request, tmp_path_factory):
    """``layout_shards(layout, data="ours")``: the shards of the ``data`` tree ("ours" |
    "release") in an image layout ("planar": ours_shards / release_shards), each made once per
    session when first asked for. A module that takes it imports the tree and shard fixtures
    too: they are looked up by name in it."""
    def get(layout: str, data: str = "ours") -> Path:
        if layout == "planar":
            return request.getfixturevalue(f"{data}_shards")
        tree = request.getfixturevalue(f"{data}_tree")

        def build(out):
            shard(tree, out, layout_config(layout, data))
            return out
        return cached(f"{layout}_{data}", tmp_path_factory, build)
    return get
