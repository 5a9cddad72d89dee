"""What tools/gpu/check.sh carries to the device machine, the one device `run` call that uses it,
and the dry run here that proves the call needs nothing else.

    bash tools/gpu/check.sh prepare    # here: .whl/ and .gl/, the checks, then the call to make
    bash tools/gpu/check.sh check      # the checks on what .whl/ and .gl/ hold now, then the call
    bash tools/gpu/check.sh command [--part install]   # the call (or one part of its command)
    bash tools/gpu/check.sh dry-run    # the call's command here, as on the device, without CUDA

The device's python3 (3.12, CUDA torch) lacks some of our dependencies and cannot fetch them, so
``prepare`` downloads the wheels of tools/gpu/carried.txt for CPython 3.12 manylinux x86-64 into
.whl/ (one version each; a pure-Python release that PyPI has as source only is built into a
wheel here), and the GL/EGL loader debs into .gl/. Its checks: .whl/ holds the carried list one
for one, every requirement of a carried wheel is carried or already on the device
(tools/gpu/device_has.txt), and what travels (the files git does not ignore, shared/, .whl/ and
.gl/) stays under the device tool's 64 MiB.

``dry-run`` clones the last commit into a scratch folder, copies .whl/ and .gl/ into it (as
`carry` does), makes a Python 3.12 venv that holds tools/gpu/device_has.txt and nothing else
(torch: PyPI's build, which runs without a GPU), and runs the call's command there with no GPU
visible: the same pip line installs the wheels into a scratch --target folder with that folder
and the checkout on PYTHONPATH, then every stage runs, the CUDA ones skipped and saying so, under
stage limits and a budget DRY_SCALE times the device's (GPU_CHECK_SCALE). Only the debs are not
unpacked (that writes into /): this machine's own GL libraries render instead. Standard library
and pip only: it runs with any python3 that has pip.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "tools" / "gpu" / "check.sh"
CARRIED = ROOT / "tools" / "gpu" / "carried.txt"
DEVICE_HAS = ROOT / "tools" / "gpu" / "device_has.txt"
WHEELS = ".whl"
DEBS = ".gl"
PAYLOAD_LIMIT = 64 * 2**20  # the device tool's limit on the working tree that travels
COMMAND_LIMIT = 2000  # the device tool's limit on a command's length
OUT_FILES_LIMIT = 8  # the device tool brings back at most 8 files from $OUT
# The EGL/GL loaders (glvnd) pyrender needs; the NVIDIA driver on the device supplies the rest.
GL_PACKAGES = ("libegl1", "libglvnd0", "libopengl0", "libgl1", "libglx0", "libgles2")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
             "manylinux2014_x86_64", "manylinux1_x86_64")
# The device's interpreter, for the requirement markers of the carried wheels.
DEVICE_MARKERS = {"python_version": "3.12", "python_full_version": "3.12.3", "sys_platform": "linux",
                  "platform_system": "Linux", "platform_machine": "x86_64", "os_name": "posix",
                  "implementation_name": "cpython", "platform_python_implementation": "CPython"}
DRY_PYTHON = next((p for p in ("/root/.pyenv/versions/3.12.1/bin/python",) if Path(p).exists()),
                  "python3.12")  # a Python 3.12 here (override: --python)
DRY_TORCH = "torch==2.13.0"
DRY_VENV = Path.home() / ".cache" / "vipc-toolkit" / "gpu-dryrun-venv"  # 5 GB, kept between runs
DRY_SCALE = 4  # the dry run's stage limits and budget: the device's times this (GPU_CHECK_SCALE)
SITE = "${TMPDIR:-/tmp}/vipc-site"  # the scratch --target folder
EGL_VENDOR = "/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json"  # the driver's, not in glvnd's path
PARTS = {
    "gl": (f"for f in {DEBS}/*.deb; do dpkg -x $f /; done; ldconfig; "
           f"[ -f {EGL_VENDOR} ] && export __EGL_VENDOR_LIBRARY_FILENAMES={EGL_VENDOR}"),
    "install": (f"python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade "
                f"--target {SITE} {WHEELS}/*.whl && export PYTHONPATH={SITE}:$PWD || exit"),
    "stages": "PYTHONUNBUFFERED=1 bash tools/gpu/check.sh run",
}
TIMEOUT_OVER_BUDGET_S = 90  # the install, the last stage's end and the summary; 15 device minutes hold a rerun


def stage_budget() -> int:
    """The seconds after which tools/gpu/check.sh run starts no stage: its BUDGET line's default."""
    found = re.search(r"^BUDGET=\$\(\(\$\{GPU_CHECK_BUDGET:-(\d+)\}", SCRIPT.read_text(), flags=re.M)
    if found is None:
        raise SystemExit(f"{SCRIPT}: no BUDGET=$((${{GPU_CHECK_BUDGET:-N}} ... line to read the budget from")
    return int(found.group(1))


def normalize(name: str) -> str:
    """PEP 503 name: 'PyOpenGL' and 'pyopengl', 'freetype_py' and 'freetype-py' are one."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_list(path: Path) -> list[str]:
    """The non-comment lines of a requirement list."""
    return [s for line in path.read_text().splitlines() if (s := line.split("#", 1)[0].strip())]


def pins() -> dict[str, str]:
    """tools/gpu/carried.txt as {normalized name: version}."""
    out = {}
    for line in read_list(CARRIED):
        name, sep, version = line.partition("==")
        if not sep or not version.strip():
            raise SystemExit(f"{CARRIED}: {line!r} is not NAME==VERSION")
        out[normalize(name.strip())] = version.strip()
    return out


def device_has() -> set[str]:
    return {normalize(n) for n in read_list(DEVICE_HAS)}


def requirement_names(requirements: list[str]) -> set[str]:
    """Names of the requirements (Requires-Dist values) that the device's Python needs: those
    under an extra or a marker false there (another Python, Windows) are left out."""
    from pip._vendor.packaging.requirements import Requirement  # pip is needed here anyway

    names = set()
    for text in requirements:
        req = Requirement(text)
        if req.marker is None or req.marker.evaluate({**DEVICE_MARKERS, "extra": ""}):
            names.add(normalize(req.name))
    return names


def wheel_requirements(wheel: Path) -> list[str]:
    """The Requires-Dist values of a wheel's METADATA."""
    with zipfile.ZipFile(wheel) as z:
        name = next((n for n in z.namelist() if n.endswith(".dist-info/METADATA")), None)
        if name is None:
            raise SystemExit(f"{wheel}: no .dist-info/METADATA in it (not a wheel?)")
        text = z.read(name).decode()
    return [line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("Requires-Dist:")]


def wheel_dist(wheel: Path) -> tuple[str, str]:
    """(normalized name, version) of a wheel file name."""
    name, version = wheel.name.split("-")[:2]
    return normalize(name), version


def missing_requirements(requires: dict[str, set[str]]) -> list[str]:
    """'pkg needs dep' for each requirement that is neither carried nor on the device."""
    have = set(pins()) | device_has()
    return [f"{pkg} needs {dep}" for pkg, deps in sorted(requires.items()) for dep in sorted(deps - have)]


def download_wheels(folder: Path) -> None:
    """One wheel per pin in ``folder``; files of anything else are removed (two versions of one
    package stop the install on the device)."""
    folder.mkdir(exist_ok=True)
    wanted = pins()
    for f in folder.iterdir():
        if f.suffix != ".whl" or wanted.get(wheel_dist(f)[0]) != wheel_dist(f)[1]:
            f.unlink()
    have = {wheel_dist(f)[0] for f in folder.glob("*.whl")}
    pip = [sys.executable, "-m", "pip"]
    for name, version in wanted.items():
        if name in have:
            continue
        spec = f"{name}=={version}"
        platforms = [a for p in PLATFORMS for a in ("--platform", p)]
        got = subprocess.run([*pip, "download", "--quiet", "--no-deps", "--only-binary=:all:",
                              "--python-version", "3.12", "--implementation", "cp", *platforms,
                              "-d", str(folder), spec], stderr=subprocess.DEVNULL)
        if got.returncode != 0:
            # Source only on PyPI: build it here, and carry it only if the wheel is pure Python.
            print(f"{spec}: no 3.12 manylinux wheel; building one from the source release", file=sys.stderr)
            with tempfile.TemporaryDirectory() as tmp:
                subprocess.run([*pip, "wheel", "--quiet", "--no-deps", "--no-binary", name, "-w", tmp, spec],
                               check=True)
                (built,) = Path(tmp).glob("*.whl")
                if not built.name.endswith("-none-any.whl"):
                    raise SystemExit(f"{spec}: the wheel built here ({built.name}) is not pure Python")
                shutil.move(str(built), folder / built.name)


def download_debs(folder: Path) -> None:
    """The GL/EGL loader debs for amd64, through a private package list (the device tool's
    recipe: the machine's own apt state is left alone)."""
    folder.mkdir(exist_ok=True)
    if all(any(folder.glob(f"{p}_*.deb")) for p in GL_PACKAGES):
        return
    lists = Path(tempfile.gettempdir()) / "amd64"
    (lists / "partial").mkdir(parents=True, exist_ok=True)
    opts = ["-oAPT::Architecture=amd64", "-oAPT::Architectures=amd64", f"-oDir::State::Lists={lists}",
            "-oAPT::Sandbox::User=root"]  # the _apt user cannot write into the checkout
    subprocess.run(["apt-get", "-q", *opts, "update"], check=True, stdout=subprocess.DEVNULL)
    subprocess.run(["apt-get", "-q", *opts, "download", *GL_PACKAGES], check=True, cwd=folder)


def travelling_files(root: Path) -> list[Path]:
    """What a device call sends: tracked and untracked-not-ignored files, shared/, the carried
    folders."""
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            cwd=root, check=True, capture_output=True).stdout.decode().split("\0")
    files = {root / f for f in listed if f}
    for folder in ("shared", WHEELS, DEBS):
        files |= {f for f in (root / folder).rglob("*") if f.is_file()}
    return sorted(f for f in files if f.is_file() and not f.is_symlink())


def checks(root: Path) -> dict:
    """The wheels of .whl/ against the carried list, their requirement closure, the debs of .gl/
    and the payload's size; exits with the first problem found."""
    folder = root / WHEELS
    wheels = sorted(folder.glob("*.whl"))
    if not wheels:
        raise SystemExit(f"{folder}: no wheels (run: bash tools/gpu/check.sh prepare)")
    held = [wheel_dist(w) for w in wheels]
    if sorted(held) != sorted(pins().items()):
        raise SystemExit(f"{folder}: the wheels {sorted(held)} do not match {CARRIED.name} one for one "
                         f"(run prepare)")
    missing = missing_requirements({wheel_dist(w)[0]: requirement_names(wheel_requirements(w)) for w in wheels})
    if missing:
        raise SystemExit(f"{folder}: requirements neither carried nor on the device: "
                         f"{'; '.join(missing)} (add them to {CARRIED.name} or, if the device tool's "
                         f"KINDS.md lists them, {DEVICE_HAS.name})")
    absent = [p for p in GL_PACKAGES if not any((root / DEBS).glob(f"{p}_*.deb"))]
    if absent:
        raise SystemExit(f"{root / DEBS}: missing debs {', '.join(absent)} (run prepare)")
    files = travelling_files(root)
    size = sum(f.stat().st_size for f in files)
    carried = sum(f.stat().st_size for f in files if f.relative_to(root).parts[0] in (WHEELS, DEBS))
    if size >= PAYLOAD_LIMIT:
        raise SystemExit(f"{root}: the payload is {size / 2**20:.1f} MiB, over the device tool's "
                         f"{PAYLOAD_LIMIT // 2**20} MiB")
    return {"payload_mib": round(size / 2**20, 1), "carried_mib": round(carried / 2**20, 1),
            "files": len(files), "wheels": [w.name for w in wheels]}


def command() -> str:
    return "; ".join(PARTS.values())


def call() -> dict:
    """The device tool's `run` arguments."""
    return {"command": command(), "carry": [WHEELS, DEBS], "timeout_s": stage_budget() + TIMEOUT_OVER_BUDGET_S}


def stand_in_venv(python: str, venv: Path) -> Path:
    """A venv of ``python`` holding the device's packages (tools/gpu/device_has.txt, torch
    pinned) and nothing else; made once, brought up to the list on each call."""
    if not (venv / "bin" / "python3").exists():
        subprocess.run([python, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python3"
    got = subprocess.run([str(py), "-m", "pip", "install", "-q", DRY_TORCH, "-r", str(DEVICE_HAS)],
                         capture_output=True, text=True)
    if got.returncode != 0:
        said = [line for line in got.stderr.splitlines() if not line.startswith("WARNING")]
        raise SystemExit(f"{venv}: pip could not install {DEVICE_HAS.name}: " + "\n".join(said[-10:]))
    listed = subprocess.run([str(py), "-m", "pip", "list", "--format", "json"], check=True,
                            capture_output=True, text=True).stdout
    extra = sorted({normalize(d["name"]) for d in json.loads(listed)} - device_has())
    if extra:
        raise SystemExit(f"{venv}: holds {', '.join(extra)}, which {DEVICE_HAS.name} does not list: add "
                         f"them there if the device has them (KINDS.md), else remove the venv")
    return py


def dry_run(python: str, venv: Path, keep: Path | None) -> int:
    """The call's command in a fresh clone, in the stand-in venv, with no GPU visible; returns the
    number of stages that failed (a CUDA stage skipped for want of CUDA is no failure)."""
    sizes = checks(ROOT)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout
    if dirty:
        print("note: the dry run tests the last commit; these changes are not in it:\n" + dirty, file=sys.stderr)
    py = stand_in_venv(python, venv)
    scratch = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="gpu-dryrun-"))
    clone, out, tmp = scratch / "clone", scratch / "out", scratch / "tmp"
    for d in (clone, out, tmp):
        shutil.rmtree(d, ignore_errors=True)
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)], check=True)
    for folder in (WHEELS, DEBS):
        shutil.copytree(ROOT / folder, clone / folder)
    out.mkdir()
    tmp.mkdir()
    # The device's environment: python3 is the venv's, no GPU, nothing of this machine's Python
    # or pip set-up (its PYTHONPATH, venv, index and find-links) leaks in.
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("PYTHON", "PIP_", "VIRTUAL_ENV", "CONDA"))}
    env.update(PATH=f"{py.parent}:{env['PATH']}", CUDA_VISIBLE_DEVICES="", OUT=str(out), TMPDIR=str(tmp),
               PIP_CONFIG_FILE=os.devnull, GPU_CHECK_SCALE=str(DRY_SCALE))
    # Everything but unpacking the debs, which writes into / (here, this machine's own GL stays).
    script = "; ".join(v for k, v in PARTS.items() if k != "gl")
    print(f"dry run in {clone} (payload {sizes['payload_mib']} MiB): {script}", file=sys.stderr)
    subprocess.run(["bash", "-c", script], cwd=clone, env=env)
    try:
        return report_dry_run(out)
    finally:
        if keep is None:
            shutil.rmtree(scratch, ignore_errors=True)


def report_dry_run(out: Path) -> int:
    """Checks what a run left in ``out`` against the device tool's return limits and reads the
    stages' outcome off summary.json; returns the number of failed stages."""
    files = [f for f in out.rglob("*") if f.is_file()]
    if len(files) > OUT_FILES_LIMIT:
        raise SystemExit(f"{out}: {len(files)} files, over the {OUT_FILES_LIMIT} the device tool returns")
    if not (out / "summary.json").exists():
        raise SystemExit(f"{out}: no summary.json (the run stopped before its summary)")
    stages = json.loads((out / "summary.json").read_text())["stages"]
    failed = [s["name"] for s in stages if s["status"] not in ("ok", "skipped")]
    budget = [s["name"] for s in stages if s["status"] == "skipped" and "CUDA" not in s["note"]]
    for s in stages:
        print(f"{s['name']:16s} {s['status']:8s} {s['seconds']:>4}s  {s['note']}", file=sys.stderr)
    print(f"{len(files)} files in {out}: {', '.join(sorted(f.name for f in files))}", file=sys.stderr)
    if budget:
        print(f"skipped for another reason than CUDA: {', '.join(budget)}", file=sys.stderr)
    return len(failed) + len(budget)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("prepare", "check", "command", "dry-run"))
    ap.add_argument("--part", choices=tuple(PARTS), help="command: print this part of it only")
    ap.add_argument("--python", default=DRY_PYTHON, help="dry-run: the Python 3.12 to make the venv with")
    ap.add_argument("--venv", type=Path, default=DRY_VENV, help="dry-run: the stand-in venv (made if absent)")
    ap.add_argument("--keep", type=Path, help="dry-run: work in this folder (clone/, out/) and keep it")
    args = ap.parse_args()
    if args.action == "command":
        print(PARTS[args.part] if args.part else json.dumps(call(), indent=1))
        return
    if args.action == "dry-run":
        failed = dry_run(args.python, args.venv, args.keep)
        print("dry run: " + (f"{failed} stage(s) failed" if failed else "every stage ran or was skipped for CUDA"),
              file=sys.stderr)
        sys.exit(1 if failed else 0)
    if args.action == "prepare":
        download_wheels(ROOT / WHEELS)
        download_debs(ROOT / DEBS)
    sizes = checks(ROOT)
    print(f"payload {sizes['payload_mib']} MiB of {PAYLOAD_LIMIT // 2**20} ({sizes['carried_mib']} MiB carried, "
          f"{sizes['files']} files); {len(sizes['wheels'])} wheels, {len(GL_PACKAGES)} debs", file=sys.stderr)
    print("device run call (the device tool's `run` with these arguments):", file=sys.stderr)
    print(json.dumps(call(), indent=1))


if __name__ == "__main__":
    main()
