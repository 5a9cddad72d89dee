"""A clone that stays small: no tracked file over 5 MB outside the bundled weights, apart from the
saved state of a pretraining run still going, and no file committed twice (issue 37)."""

from __future__ import annotations

import subprocess
from collections import defaultdict
from pathlib import Path

import pytest

from xmfnet import pretrained
from tool_loader import load_tool

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 5 * 10**6  # bytes
COPY_MIN = 64 * 2**10  # smaller identical files (an empty __init__.py, a tiny fixture) may repeat


def _pretrain_tool():
    return load_tool("pretrain/pretrain.py")


def runs_going(models: list[str], bundled: list[str]) -> set[str]:
    """The pretraining runs still going: a model of tools/pretrain MODELS not bundled yet."""
    return set(models) - set(bundled)


def oversized(sizes: dict[str, int], going: set[str]) -> list[str]:
    """The tracked files (path: bytes) over LIMIT, apart from the bundled weights and the saved
    state (``pretrain/<run>/last.pt``) of a run still going."""
    allowed = {f"pretrain/{name}/last.pt" for name in going}
    return [f"{path} ({size / 1e6:.1f} MB)" for path, size in sorted(sizes.items())
            if size > LIMIT and not path.startswith("xmfnet/pretrained/") and path not in allowed]


def _git(*args: str) -> str:
    got = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
    if got.returncode:
        pytest.skip(f"not a git checkout ({got.stderr.strip()})")
    return got.stdout


def _tracked() -> list[tuple[str, str]]:
    """(blob sha, path) of every tracked file."""
    rows = []
    for line in _git("ls-files", "-s", "-z").split("\0"):
        if line:
            meta, path = line.split("\t", 1)
            rows.append((meta.split()[1], path))
    return rows


def test_the_rule_refuses_big_files_but_a_running_state_and_the_weights():
    going = runs_going(["open-small-2048in", "procedural-small-2048in"], ["procedural-small-2048in"])
    assert going == {"open-small-2048in"}
    sizes = {"pretrain/open-small-2048in/last.pt": 7 * 10**6,  # still going: its state may be committed
             "pretrain/procedural-small-2048in/last.pt": 7 * 10**6,  # bundled: its state must go
             "xmfnet/pretrained/procedural-small-2048in.pt": 9 * 10**6,
             "docs/results/big.png": LIMIT + 1, "docs/results/small.png": LIMIT}
    assert oversized(sizes, going) == ["docs/results/big.png (5.0 MB)",
                                       "pretrain/procedural-small-2048in/last.pt (7.0 MB)"]


def test_no_tracked_file_over_5_mb_outside_the_bundled_weights():
    models = [spec.name for spec in _pretrain_tool().MODELS.values()]
    sizes = {path: (ROOT / path).stat().st_size for _, path in _tracked() if (ROOT / path).is_file()}
    assert oversized(sizes, runs_going(models, pretrained.names())) == []


def test_no_file_is_committed_twice():
    paths = defaultdict(list)
    for blob, path in _tracked():
        if (ROOT / path).is_file() and (ROOT / path).stat().st_size >= COPY_MIN:
            paths[blob].append(path)
    assert [p for p in paths.values() if len(p) > 1] == []


def test_save_keeps_a_running_state_and_bundle_leaves_only_the_curve(tmp_path, monkeypatch):
    import torch

    tool = _pretrain_tool()
    monkeypatch.setattr(tool, "STATE", tmp_path / "pretrain")
    spec = tool.MODELS["supervised"]
    run_dir = tmp_path / "run"
    (run_dir / "curve" / "step-000050").mkdir(parents=True)
    (run_dir / "curve" / "step-000050" / "metrics.json").write_text("{}")
    (run_dir / "metrics.jsonl").write_text('{"kind": "step"}\n')
    (run_dir / "wall_time.jsonl").write_text('{"seconds": 1}\n')
    last = run_dir / "last.pt"
    torch.save({"step": 50}, last)
    state = tmp_path / "pretrain" / spec.name

    def files():
        return sorted(p.relative_to(state).as_posix() for p in state.rglob("*") if p.is_file())

    tool.save_state(spec, run_dir, last)  # --stage save: the run goes on in a later session
    assert files() == ["curve/step-000050/metrics.json", "last.pt", "metrics.jsonl", "wall_time.jsonl"]
    tool.save_state(spec, run_dir, last, ended=True)  # what --stage bundle leaves
    assert files() == ["curve/step-000050/metrics.json", "wall_time.jsonl"]
