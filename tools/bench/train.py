"""Benchmark xmfnet training pieces: model forward+backward, Chamfer, FPS, renderer.

Usage:
    python tools/bench/train.py [--threads 2] [--repeats 5] [--devices cpu cuda] [--json out.json]
        [--reference-dir XMFnet]

With ``--reference-dir`` (a checkout of the authors' code, github diegovalsesia/XMFnet, and
torchvision installed) the authors' supervised network runs beside ours in the same process
and the same run (their CUDA-only FPS and index offsets replaced by naive PyTorch, see
xmfnet/reference_code.py), timed and measured the same way, with the ratio ours / theirs.

Every figure is the median over ``--repeats`` timed runs after one warm-up run, and
is printed beside the device it ran on. Peak memory of the Chamfer distance is
measured in a fresh subprocess once the inputs exist: on CPU as the peak resident set
size above the current one (Linux: the VmHWM high-water mark after resetting it through
/proc/self/clear_refs; elsewhere the growth of ``resource.getrusage`` maxrss), on CUDA
as ``torch.cuda.max_memory_allocated`` above the inputs.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from xmfnet.config import get_config
from xmfnet.losses import chamfer_l1
from xmfnet.nn import XMFnet
from xmfnet.ops import sample_farthest_points
from xmfnet.render import render_silhouette


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name} ({torch.get_num_threads()} threads)"


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median seconds of fn() over ``repeats`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def model_step(preset: str, batch: int, device: torch.device, reference_dir: str | None = None):
    """One training step's forward+backward (L1 Chamfer to a random 2048-point GT) of our
    network of ``preset``, or of the authors' supervised network when ``reference_dir``."""
    torch.manual_seed(0)
    if reference_dir is None:
        model = XMFnet(get_config(preset)).to(device).train()
        forward = model
    else:
        from xmfnet.reference_code import load_reference_network, reference_forward

        model = load_reference_network(reference_dir, "supervised").to(device).train()

        def forward(p, i):
            return reference_forward(model, p, i)
    points = 2048 if reference_dir is not None else get_config(preset).num_points
    partial = torch.rand(batch, points, 3, device=device) - 0.5
    image = torch.rand(batch, 3, 224, 224, device=device)
    gt = torch.rand(batch, 2048, 3, device=device) - 0.5

    def step():
        model.zero_grad(set_to_none=True)
        chamfer_l1(forward(partial, image), gt).backward()

    return step


def bench_model(preset: str, batch: int, device: torch.device, repeats: int, reference_dir: str | None = None) -> float:
    return timed(model_step(preset, batch, device, reference_dir), device, repeats)


def bench_chamfer(batch: int, n: int, device: torch.device, repeats: int) -> float:
    return timed(chamfer_step(batch, n, device), device, repeats)


def bench_fps(batch: int, n: int, k: int, device: torch.device, repeats: int) -> float:
    x = torch.rand(batch, n, 3, device=device)
    return timed(lambda: sample_farthest_points(x, k), device, repeats)


def bench_render(batch: int, n: int, device: torch.device, repeats: int) -> float:
    f = 112 / 0.4
    K = torch.tensor([[f, 0.0, 111.5], [0.0, f, 111.5], [0.0, 0.0, 1.0]], device=device).expand(batch, 3, 3)
    R = torch.eye(3, device=device).expand(batch, 3, 3)
    t = torch.tensor([0.0, 0.0, 2.5], device=device).expand(batch, 3)
    pts = (torch.rand(batch, n, 3, device=device) - 0.5).requires_grad_(True)
    return timed(lambda: render_silhouette(pts, K, R, t, (224, 224)).sum().backward(), device, repeats)


_MEMORY_CHILD = r"""
import runpy, sys, torch
bench = runpy.run_path(sys.argv[1])  # this file's functions, without running its main
device = torch.device(sys.argv[2])
torch.set_num_threads(int(sys.argv[3]))
bench["chamfer_step"](1, 8, device)()  # load the kernels before measuring
print(bench["peak_extra_mb"](eval(sys.argv[4], {**bench, "device": device}), device))
"""


def _child_peak_mb(step_expr: str, device: torch.device) -> float:
    """peak_extra_mb of the step ``step_expr`` builds (bench_train names, ``device``), in a fresh
    process so nothing measured before counts."""
    out = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, __file__, device.type,
                          str(torch.get_num_threads()), step_expr], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def peak_extra_mb(fn, device: torch.device) -> float:
    """Peak memory (MiB) fn() takes above what is held when it starts: the CUDA allocator's
    peak, or on Linux the resident set's high-water mark after resetting it."""
    if device.type == "cuda":
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20

    def status_kb(key):
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith(key))

    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    base = status_kb("VmRSS:")
    fn()
    return (status_kb("VmHWM:") - base) / 1024


def model_peak_mb(batch: int, device: torch.device, reference_dir: str | None = None) -> float:
    """Peak extra memory (MiB) of the paper network's first forward+backward (gradients
    included), in a fresh process."""
    return _child_peak_mb(f"model_step('paper', {batch}, device, {reference_dir!r})", device)


def chamfer_step(batch: int, n: int, device: torch.device, naive: bool = False):
    """One L1 Chamfer forward+backward; ``naive`` keeps the full (B, N, M) matrix for autograd."""
    x = torch.rand(batch, n, 3, device=device, requires_grad=True)
    y = torch.rand(batch, n, 3, device=device)

    def step():
        if naive:
            d = torch.cdist(x, y) ** 2
            (0.5 * (d.min(2).values.sqrt().mean() + d.min(1).values.sqrt().mean())).backward()
        else:
            chamfer_l1(x, y).backward()

    return step


def chamfer_peak_mb(batch: int, n: int, device: torch.device, naive: bool = False) -> float:
    """Peak extra memory (MiB) of one Chamfer forward+backward, in a fresh process."""
    return _child_peak_mb(f"chamfer_step({batch}, {n}, device, {naive})", device)


def run(devices: list[torch.device], repeats: int, reference_dir: str | None = None) -> list[dict]:
    rows = []
    for dev in devices:
        name = device_name(dev)

        def add(what: str, value: float, unit: str) -> None:
            rows.append({"benchmark": what, "value": value, "unit": unit, "device": name})
            print(f"{what:<52s} {value:10.3f} {unit:<4s} [{name}]", flush=True)

        ours = bench_model("paper", 8, dev, repeats)
        add("model fwd+bwd, paper preset, B=8", ours, "s")
        if reference_dir:
            theirs = bench_model("paper", 8, dev, repeats, reference_dir)
            add("  authors' code (naive FPS), B=8", theirs, "s")
            add("  ratio ours / authors'", ours / theirs, "x")
        add("model fwd+bwd peak extra memory, paper preset, B=32", model_peak_mb(32, dev), "MiB")
        if reference_dir:
            add("  authors' code, B=32", model_peak_mb(32, dev, reference_dir), "MiB")
        add("model fwd+bwd, small preset, B=8", bench_model("small", 8, dev, repeats), "s")
        add("model fwd+bwd, small preset, B=32", bench_model("small", 32, dev, repeats), "s")
        if dev.type == "cuda":
            add("model fwd+bwd, paper preset, B=128", bench_model("paper", 128, dev, repeats), "s")
        add("chamfer L1 fwd+bwd, B=32, N=M=2048", bench_chamfer(32, 2048, dev, repeats), "s")
        add("chamfer L1 fwd+bwd peak extra memory, B=32, N=2048", chamfer_peak_mb(32, 2048, dev), "MiB")
        add("  same, naive full distance matrix (reference)", chamfer_peak_mb(32, 2048, dev, naive=True), "MiB")
        add("FPS 2048 -> 1024, B=32", bench_fps(32, 2048, 1024, dev, repeats), "s")
        add("render fwd+bwd, B=32, N=2048, 224x224", bench_render(32, 2048, dev, repeats), "s")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, plus cuda when available")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    parser.add_argument("--reference-dir", default=None, help="a checkout of diegovalsesia/XMFnet to compare with")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    rows = run([torch.device(n) for n in names], args.repeats, args.reference_dir)
    if args.json:
        args.json.write_text(json.dumps({"torch": torch.__version__, "repeats": args.repeats, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
