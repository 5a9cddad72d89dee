"""Benchmark xmfnet training pieces: model forward+backward, Chamfer, FPS, renderer.

Usage:
    python tools/bench_train.py [--threads 2] [--repeats 5] [--devices cpu cuda] [--json out.json]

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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xmfnet.config import get_config  # noqa: E402
from xmfnet.losses import chamfer_l1  # noqa: E402
from xmfnet.nn import XMFnet  # noqa: E402
from xmfnet.ops import sample_farthest_points  # noqa: E402
from xmfnet.render import render_silhouette  # noqa: E402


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


def bench_model(preset: str, batch: int, device: torch.device, repeats: int) -> float:
    cfg = get_config(preset)
    torch.manual_seed(0)
    model = XMFnet(cfg).to(device).train()
    partial = torch.rand(batch, cfg.num_points, 3, device=device) - 0.5
    image = torch.rand(batch, 3, 224, 224, device=device)
    gt = torch.rand(batch, 2048, 3, device=device) - 0.5

    def step():
        model.zero_grad(set_to_none=True)
        chamfer_l1(model(partial, image), gt).backward()

    return timed(step, device, repeats)


def bench_chamfer(batch: int, n: int, device: torch.device, repeats: int) -> float:
    x = torch.rand(batch, n, 3, device=device, requires_grad=True)
    y = torch.rand(batch, n, 3, device=device)
    return timed(lambda: chamfer_l1(x, y).backward(), device, repeats)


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
import resource, sys, torch
sys.path.insert(0, sys.argv[1])
from xmfnet.losses import chamfer_l1
device, batch, n, threads, naive = sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6] == "1"
torch.set_num_threads(threads)
x = torch.rand(batch, n, 3, device=device, requires_grad=True)
y = torch.rand(batch, n, 3, device=device)
def run():
    if naive:  # full (B, N, M) matrix kept for autograd, for comparison
        d = torch.cdist(x, y) ** 2
        (0.5 * (d.min(2).values.sqrt().mean() + d.min(1).values.sqrt().mean())).backward()
    else:
        chamfer_l1(x, y).backward()
def status_kb(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key))
if device == "cuda":
    torch.cuda.synchronize(); base = torch.cuda.memory_allocated(); torch.cuda.reset_peak_memory_stats()
    run(); torch.cuda.synchronize(); print((torch.cuda.max_memory_allocated() - base) / 2**20)
else:
    small = torch.rand(1, 8, 3, requires_grad=True); chamfer_l1(small, small.detach()).backward()  # load kernels
    try:  # Linux: reset the RSS high-water mark to the current RSS, then read it back
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        base = status_kb("VmRSS:"); run(); print((status_kb("VmHWM:") - base) / 1024)
    except OSError:  # fall back to the growth of ru_maxrss (a lower bound)
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        run(); print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024)
"""


def chamfer_peak_mb(batch: int, n: int, device: torch.device, naive: bool = False) -> float:
    """Peak extra memory (MiB) of one Chamfer forward+backward, in a fresh process."""
    out = subprocess.run(
        [sys.executable, "-c", _MEMORY_CHILD, str(ROOT), device.type, str(batch), str(n),
         str(torch.get_num_threads()), "1" if naive else "0"],
        capture_output=True, text=True, check=True,
    )
    return float(out.stdout.strip().splitlines()[-1])


def run(devices: list[torch.device], repeats: int) -> list[dict]:
    rows = []
    for dev in devices:
        name = device_name(dev)

        def add(what: str, value: float, unit: str) -> None:
            rows.append({"benchmark": what, "value": value, "unit": unit, "device": name})
            print(f"{what:<52s} {value:10.3f} {unit:<4s} [{name}]", flush=True)

        add("model fwd+bwd, paper preset, B=8", bench_model("paper", 8, dev, repeats), "s")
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
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    rows = run([torch.device(n) for n in names], args.repeats)
    if args.json:
        args.json.write_text(json.dumps({"torch": torch.__version__, "repeats": args.repeats, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
