"""tools/gpu/check.sh and tools/gpu/payload.py: the carried wheel list is closed under its
requirements, the payload checks, the device call within the tool's limits, and a run's results
in at most 8 files with every stage in them (the dry run itself: docs/CLUSTER.md, "The GPU check")."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from tool_loader import load_tool

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "gpu" / "check.sh"


def _load(name: str):
    return load_tool(f"gpu/{name}.py")


payload = _load("payload")
gpu_check = _load("check")


def test_carried_wheels_need_only_what_is_carried_or_on_the_device():
    # The test venv holds the carried packages (they are the project's dependencies and theirs):
    # their Requires-Dist, read for the device's Python, must each be carried or on the device.
    requires = {}
    for name in payload.pins():
        try:
            requires[name] = payload.requirement_names(importlib.metadata.requires(name) or [])
        except importlib.metadata.PackageNotFoundError:
            pytest.fail(f"{name} (tools/gpu/carried.txt) is not installed in the test venv")
    assert payload.missing_requirements(requires) == []
    assert "pyopengl" in requires["pyrender"] and "braceexpand" in requires["webdataset"]
    # Every runtime dependency of the project is carried or on the device.
    project = payload.requirement_names(importlib.metadata.requires("vipc-toolkit"))
    assert project - set(payload.pins()) - payload.device_has() == set()


def test_requirement_markers_are_read_for_the_device():
    names = payload.requirement_names([
        "numpy>=1.20", "pywin32; sys_platform == 'win32'", "sphinx; extra == 'docs'",
        "tomli; python_version < '3.11'", "typing-extensions; python_version >= '3.8'", "Pillow (>=9)"])
    assert names == {"numpy", "typing-extensions", "pillow"}
    assert payload.missing_requirements({"x": {"numpy", "not-a-package"}}) == ["x needs not-a-package"]


def _fake_wheel(folder: Path, name: str, version: str, requires: list[str]) -> Path:
    path = folder / f"{name.replace('-', '_')}-{version}-py3-none-any.whl"
    meta = "Metadata-Version: 2.1\nName: {}\nVersion: {}\n{}".format(
        name, version, "".join(f"Requires-Dist: {r}\n" for r in requires))
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{name.replace('-', '_')}-{version}.dist-info/METADATA", meta)
    return path


@pytest.fixture
def checkout(tmp_path):
    """A git checkout with a tracked file, an untracked one, an ignored one, and .whl/ and .gl/
    as prepare leaves them (fake wheels of every pin, each needing numpy; fake debs)."""
    root = tmp_path / "repo"
    root.mkdir()
    subprocess.run(["git", "init", "-q", str(root)], check=True)
    (root / ".gitignore").write_text("/.whl/\n/.gl/\n/big/\n")
    (root / "tracked.bin").write_bytes(b"t" * 1000)
    subprocess.run(["git", "add", "."], cwd=root, check=True)
    (root / "untracked.bin").write_bytes(b"u" * 2000)
    (root / "big").mkdir()
    (root / "big" / "ignored.bin").write_bytes(b"i" * 10**6)
    (root / ".whl").mkdir()
    for name, version in payload.pins().items():
        _fake_wheel(root / ".whl", name, version, ["numpy"])
    (root / ".gl").mkdir()
    for deb in payload.GL_PACKAGES:
        (root / ".gl" / f"{deb}_1.0_amd64.deb").write_bytes(b"d" * 100)
    return root


def test_checks_count_what_travels_and_pass_a_complete_payload(checkout):
    sizes = payload.checks(checkout)
    travelling = {f.relative_to(checkout).as_posix() for f in payload.travelling_files(checkout)}
    assert {"tracked.bin", "untracked.bin", ".gitignore"} <= travelling
    assert "big/ignored.bin" not in travelling
    assert len([f for f in travelling if f.startswith(".whl/")]) == len(payload.pins())
    assert sizes["files"] == len(travelling)
    assert sizes["payload_mib"] == round(sum((checkout / f).stat().st_size for f in travelling) / 2**20, 1)


def test_checks_refuse_an_open_requirement(checkout):
    wheel = next((checkout / ".whl").glob("trimesh-*.whl"))
    wheel.unlink()
    _fake_wheel(checkout / ".whl", "trimesh", payload.pins()["trimesh"], ["numpy", "not-a-package>=1"])
    with pytest.raises(SystemExit, match="trimesh needs not-a-package"):
        payload.checks(checkout)


def test_checks_refuse_two_versions_or_a_missing_deb(checkout):
    _fake_wheel(checkout / ".whl", "trimesh", "0.0.1", [])
    with pytest.raises(SystemExit, match="one for one"):
        payload.checks(checkout)
    next((checkout / ".whl").glob("trimesh-0.0.1-*.whl")).unlink()
    (checkout / ".gl" / "libegl1_1.0_amd64.deb").unlink()
    with pytest.raises(SystemExit, match="missing debs libegl1"):
        payload.checks(checkout)


def test_checks_refuse_a_payload_over_the_limit(checkout, monkeypatch):
    monkeypatch.setattr(payload, "PAYLOAD_LIMIT", 4000)  # the files of the checkout alone are 3 kB
    with pytest.raises(SystemExit, match="over the device tool's"):
        payload.checks(checkout)


def test_the_device_call_fits_the_tool():
    call = payload.call()
    assert len(call["command"]) <= payload.COMMAND_LIMIT
    assert 0 < payload.stage_budget() < call["timeout_s"] <= 600
    ignored = subprocess.run(["git", "check-ignore", *call["carry"]], cwd=ROOT, capture_output=True, text=True)
    assert ignored.stdout.split() == call["carry"]  # carried, so not sent twice nor committed
    install = payload.PARTS["install"]
    assert "--no-index --no-deps" in install and "export PYTHONPATH=" in install
    assert call["command"].index("dpkg -x") < call["command"].index("pip install") < call["command"].index(
        "tools/gpu/check.sh run")


def _run_script(tmp_path, budget: int) -> Path:
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "OUT": str(out), "TMPDIR": str(tmp), "GPU_CHECK_BUDGET": str(budget),
           "PY": sys.executable, "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(ROOT)}
    env.pop("GPU_CHECK_KEEP", None)
    env.pop("GPU_CHECK_SCALE", None)
    got = subprocess.run(["bash", str(SCRIPT), "run"], env=env, capture_output=True, text=True, timeout=120)
    assert got.returncode == 0, got.stderr
    assert list(tmp.iterdir()) == []  # the work folder is gone
    return out


def test_a_run_without_budget_or_cuda_skips_every_stage_and_says_why(tmp_path):
    out = _run_script(tmp_path, budget=0)
    assert sorted(f.name for f in out.iterdir()) == ["stages.log", "summary.json", "summary.md"]
    stages = json.loads((out / "summary.json").read_text())["stages"]
    declared = re.findall(r'^(?:NOTE="[^"]*" )?stage (\w+) ', SCRIPT.read_text(), flags=re.M)
    assert [s["name"] for s in stages] == declared and len(declared) == 11
    assert {s["status"] for s in stages} == {"skipped"}
    cuda = {s["name"] for s in stages if s["note"] == "no CUDA device"}
    assert cuda == {"device", "fps", "steps", "paper", "bench_train"}
    assert all(s["note"] == "the 0s budget was spent" for s in stages if s["name"] not in cuda)
    md = (out / "summary.md").read_text()
    assert all(f"| {s['name']} | skipped |" in md for s in stages)


def test_summary_holds_every_stage_in_three_files(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    work.mkdir()
    (work / "stages.tsv").write_text("env\t0\t3\t\nsteps\t0\t40\t\npaper\t1\t9\t\nloader\t124\t60\t\n"
                                     "fps\t-\t0\tno CUDA device\negl\t0\t5\t\n")
    (work / "env.json").write_text(json.dumps({"python": "3.12.3", "gl": {"ok": True, "renderer": "X"}}))
    (work / "steps.json").write_text(json.dumps({"weak-fp16": {"ok": False, "error": "E", "trace": "T" * 50},
                                                 "weak-bf16": {"ok": True, "step_s": 0.1}}))
    (work / "bench_generate.md").write_text("| case | views/s |\n|---|---|\n| chair | 63 |\n")
    (work / "paper.log").write_text("".join(f"line {i}\n" for i in range(200)))
    gpu_check.summary(work, out)
    assert sorted(f.name for f in out.iterdir()) == ["stages.log", "summary.json", "summary.md"]
    result = json.loads((out / "summary.json").read_text())
    status = {s["name"]: (s["status"], s["exit_code"]) for s in result["stages"]}
    assert status == {"env": ("ok", 0), "steps": ("failed", 0), "paper": ("failed", 1),
                      "loader": ("timed out", 124), "fps": ("skipped", None), "egl": ("ok", 0)}
    assert result["results"]["steps"]["weak-fp16"]["trace"] == "T" * 50  # the JSON keeps the trace
    assert "views/s" in result["tables"]["bench_generate"]
    md = (out / "summary.md").read_text()
    assert "| steps | failed | 0 | 40 | not ok: weak-fp16 |" in md and "T" * 50 not in md
    assert "| chair | 63 |" in md and '"renderer": "X"' in md
    log = (out / "stages.log").read_text()
    assert "line 199" in log and f"line {199 - gpu_check.LOG_TAIL}\n" not in log


def test_dry_run_report_holds_the_tool_to_its_return_limits(tmp_path):
    out = tmp_path / "out"
    work = tmp_path / "work"
    work.mkdir()
    (work / "stages.tsv").write_text("env\t0\t3\t\nfps\t-\t0\tno CUDA device\ndata\t-\t0\tthe 300s budget was spent\n")
    gpu_check.summary(work, out)
    assert payload.report_dry_run(out) == 1  # a stage skipped for the budget proves nothing
    for i in range(6):
        (out / f"extra{i}.txt").write_text("x")
    with pytest.raises(SystemExit, match="9 files, over the 8"):
        payload.report_dry_run(out)
