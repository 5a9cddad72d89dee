"""Shared fixtures: small generated trees, made once per test session."""

import os
import sys
from pathlib import Path

import pytest

# Test helper modules (naive references, data builders) import by bare name under
# --import-mode=importlib, which does not touch sys.path by itself.
for sub in ("vipcdata", "xmfnet"):
    sys.path.insert(0, str(Path(__file__).parent / sub))

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
# One intra-op thread per process (CLI subprocesses inherit it): the tests run loader workers
# and subprocesses side by side, and torch's threads spinning against them made the suite ~5x
# slower on 2 cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from vipcdata.generation.generate import GenerateConfig, generate, procedural_tasks  # noqa: E402

SMALL = GenerateConfig(views=4, size=112, points=256)


@pytest.fixture(scope="session")
def small_tree(tmp_path_factory):
    """Two objects of each of three families, 4 views at 112 px, 256 points."""
    root = tmp_path_factory.mktemp("small_tree")
    tasks = procedural_tasks([("airplane", 2), ("chair", 2), ("lamp", 2)], seed=0)
    generate(tasks, root, SMALL, workers=1, progress=False, log=lambda m: None)
    return root
