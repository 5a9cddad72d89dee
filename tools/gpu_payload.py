"""What tools/gpu_check.sh carries to the device machine, and the one device `run` call that uses it.

    python3 tools/gpu_payload.py prepare     # here: .whl/ and .gl/, the checks, then the call
    python3 tools/gpu_payload.py command [--part install]   # the call (or one part of it) only
    python3 tools/gpu_payload.py check       # the checks on what .whl/ and .gl/ hold now

The device's python3 (3.12, CUDA torch) lacks some of our dependencies and cannot fetch them, so
``prepare`` downloads the wheels of tools/gpu_carried.txt for CPython 3.12 manylinux x86-64 into
.whl/ (one version each; a pure-Python release that PyPI has as source only is built into a
wheel here), and the GL/EGL loader debs into .gl/ (the device tool's `.gl` recipe). Its checks:
every requirement of a carried wheel is carried or already on the device
(tools/gpu_device_has.txt), and what travels (the files git does not ignore, shared/, .whl/ and
.gl/) stays under the tool's 64 MiB. Standard library only: it runs with the system python3.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CARRIED = ROOT / "tools" / "gpu_carried.txt"
DEVICE_HAS = ROOT / "tools" / "gpu_device_has.txt"
WHEELS = ".whl"
DEBS = ".gl"
PAYLOAD_LIMIT = 64 * 2**20  # the device tool's limit on the working tree that travels
# The EGL/GL loaders (glvnd) pyrender needs; the NVIDIA driver on the device supplies the rest.
GL_PACKAGES = ("libegl1", "libglvnd0", "libopengl0", "libgl1", "libglx0", "libgles2")
PLATFORMS = ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64",
             "manylinux2014_x86_64", "manylinux1_x86_64")
SITE = "/tmp/vipc-site"  # the scratch --target folder on the device
STAGE_BUDGET_S = 300  # the stages' own deadline (tools/gpu_check.sh run)
TIMEOUT_S = STAGE_BUDGET_S + 60  # install and summary on top; 15 device minutes hold two tries
PARTS = {
    "gl": f"for f in {DEBS}/*.deb; do dpkg -x $f /; done; ldconfig",
    "install": (f"python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade "
                f"--target {SITE} {WHEELS}/*.whl && export PYTHONPATH={SITE}:$PWD || exit"),
    "stages": f"PYTHONUNBUFFERED=1 GPU_CHECK_BUDGET={STAGE_BUDGET_S} bash tools/gpu_check.sh run",
}


def normalize(name: str) -> str:
    """PEP 503 name: 'PyOpenGL' and 'pyopengl', 'freetype_py' and 'freetype-py' are one."""
    return re.sub(r"[-_.]+", "-", name).lower()


def read_list(path: Path) -> list[str]:
    """The non-comment lines of a requirement list."""
    return [s for line in path.read_text().splitlines() if (s := line.split("#", 1)[0].strip())]


def pins() -> dict[str, str]:
    """tools/gpu_carried.txt as {normalized name: version}."""
    out = {}
    for line in read_list(CARRIED):
        name, sep, version = line.partition("==")
        if not sep or not version.strip():
            raise SystemExit(f"{CARRIED}: {line!r} is not NAME==VERSION")
        out[normalize(name.strip())] = version.strip()
    return out


def requirement_names(metadata: str) -> set[str]:
    """Names in a METADATA text's Requires-Dist lines, less those only an extra needs."""
    names = set()
    for line in metadata.splitlines():
        if line.startswith("Requires-Dist:"):
            req = line.split(":", 1)[1]
            if "extra" not in req.partition(";")[2]:
                names.add(normalize(re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req).group(1)))
    return names


def wheel_metadata(wheel: Path) -> str:
    with zipfile.ZipFile(wheel) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        return z.read(name).decode()


def wheel_dist(wheel: Path) -> tuple[str, str]:
    """(normalized name, version) of a wheel file name."""
    name, version = wheel.name.split("-")[:2]
    return normalize(name), version


def missing_requirements(requires: dict[str, set[str]]) -> list[str]:
    """'pkg needs dep' for each requirement that is neither carried nor on the device."""
    have = set(pins()) | {normalize(n) for n in read_list(DEVICE_HAS)}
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
                              "-d", str(folder), spec])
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
    if sorted(wheel_dist(f)[0] for f in folder.glob("*.whl")) != sorted(wanted):
        raise SystemExit(f"{folder}: the wheels do not match {CARRIED.name} one for one")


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
    """The requirement closure of .whl/, the debs of .gl/ and the payload size; exits on a failure."""
    wheels = sorted((root / WHEELS).glob("*.whl"))
    if not wheels:
        raise SystemExit(f"{root / WHEELS}: no wheels (run: python3 tools/gpu_payload.py prepare)")
    missing = missing_requirements({wheel_dist(w)[0]: requirement_names(wheel_metadata(w)) for w in wheels})
    if missing:
        raise SystemExit(f"{root / WHEELS}: requirements neither carried nor on the device: "
                         f"{'; '.join(missing)} (add them to {CARRIED.name} or, if KINDS.md lists them, "
                         f"{DEVICE_HAS.name})")
    absent = [p for p in GL_PACKAGES if not any((root / DEBS).glob(f"{p}_*.deb"))]
    if absent:
        raise SystemExit(f"{root / DEBS}: missing debs {', '.join(absent)} (run prepare)")
    files = travelling_files(root)
    size = sum(f.stat().st_size for f in files)
    carried = sum(f.stat().st_size for f in files if f.relative_to(root).parts[0] in (WHEELS, DEBS))
    if size >= PAYLOAD_LIMIT:
        raise SystemExit(f"{root}: the payload is {size / 2**20:.1f} MiB, over the device tool's 64 MiB")
    return {"payload_mib": round(size / 2**20, 1), "carried_mib": round(carried / 2**20, 1),
            "files": len(files), "wheels": [w.name for w in wheels]}


def command() -> str:
    return "; ".join(PARTS.values())


def call() -> dict:
    """The device tool's `run` arguments."""
    return {"command": command(), "carry": [WHEELS, DEBS], "timeout_s": TIMEOUT_S}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("prepare", "check", "command"))
    ap.add_argument("--part", choices=tuple(PARTS), help="command: print this part of it only")
    args = ap.parse_args()
    if args.action == "command":
        print(PARTS[args.part] if args.part else json.dumps(call(), indent=1))
        return
    if args.action == "prepare":
        download_wheels(ROOT / WHEELS)
        download_debs(ROOT / DEBS)
    sizes = checks(ROOT)
    print(f"payload {sizes['payload_mib']} MiB of 64 ({sizes['carried_mib']} MiB carried, {sizes['files']} files); "
          f"{len(sizes['wheels'])} wheels, {len(GL_PACKAGES)} debs", file=sys.stderr)
    print("device run call:", file=sys.stderr)
    print(json.dumps(call(), indent=1))


if __name__ == "__main__":
    main()
