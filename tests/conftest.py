"""Shared fixtures: small generated trees, made once per test session."""

import os
import sys
from pathlib import Path

import pytest

# Test helper modules (naive references, data builders) import by bare name under
# --import-mode=importlib, which does not touch sys.path by itself.
for sub in ("", "vipcdata", "xmfnet"):
    sys.path.insert(0, str(Path(__file__).parent / sub))

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# One intra-op thread per process (CLI subprocesses inherit it): the tests run loader workers
# and subprocesses side by side, and torch's threads spinning against them made the suite ~5x
# slower on 2 cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks  # noqa: E402

SMALL = GenerateConfig(views=4, size=112, points=256)


@pytest.fixture(scope="session", autouse=True)
def verified_records(tmp_path_factory):
    """The suite's records of verified shards (vipcdata.storage.verified), not the user's."""
    os.environ["VIPC_VERIFIED_DIR"] = str(tmp_path_factory.mktemp("verified"))


@pytest.fixture(scope="session")
def small_tree(tmp_path_factory):
    """Two objects of each of three families, 4 views at 112 px, 256 points."""
    root = tmp_path_factory.mktemp("small_tree")
    tasks = procedural_tasks([("airplane", 2), ("chair", 2), ("lamp", 2)], seed=0)
    generate(tasks, root, SMALL, workers=1, progress=False, log=lambda m: None)
    return root


@pytest.fixture(scope="session")
def cli_tree(tmp_path_factory):
    """Three chairs and three airplanes, 3 views at 64 px, 256 points: the xmfnet CLI tests'
    data (each module shards it its own way)."""
    root = tmp_path_factory.mktemp("cli_tree")
    tasks = procedural_tasks([("chair", 3), ("airplane", 3)], seed=0)
    generate(tasks, root, GenerateConfig(views=3, size=64, points=256), progress=False,
             log=lambda m: None)
    return root


# A tree laid out like the public release where it matters to the protocol: GT files of
# 3,500 points (our trees store 2,048), partials of more points than the network's input.
RELEASE_LIKE = GenerateConfig(views=3, size=64, points=2500, complete_points=3500)


@pytest.fixture(scope="session")
def release_like_shards(tmp_path_factory):
    """(tree, shards folder) of two objects, 3 views, 3,500-point GTs, 2,500-point partials."""
    from vipcdata.storage.shards import ShardConfig, shard_tree

    root = tmp_path_factory.mktemp("release_like")
    tasks = procedural_tasks([("chair", 2), ("airplane", 2)], seed=0)
    generate(tasks, root / "data", RELEASE_LIKE, workers=1, progress=False, log=lambda m: None)
    shard_tree(root / "data", root / "shards", ShardConfig(image_size=0), workers=1, progress=False,
               log=lambda m: None)
    return root / "data", root / "shards"
