"""The stages of tools/gpu_check.sh, one per process (a stage that fails or crashes leaves the
others' results): ``python tools/gpu_check.py STAGE --out DIR`` writes DIR/STAGE.json, and
``summary`` gathers every stage's file into DIR/summary.json and DIR/summary.md.

Stages (CUDA only, on ``cuda:0``):
    device      the GPU, its compute capability and what ``--amp auto`` picks on it.
    fps         farthest point sampling on CUDA (a replayed graph) gives the indices of the
                loop and of the CPU kernel; the time of graph and loop.
    steps       supervised and weak training steps of the small presets in bf16 and in fp16
                with GradScaler: losses finite, the host syncs CUDA reports for a
                non-logging step (``torch.cuda.set_sync_debug_mode``), step time.
    paper       the paper preset's supervised step time and peak memory at B=32 and B=128
                (bf16), and the bytes a batch sends host -> device in the loaders' uint8
                transport form beside the float contract form.
    loader      (with --shards) the loaders converting on the GPU from pinned copies give the
                batches of converting on the CPU.
Data stages (train, eval, EGL rendering) run from the shell script itself.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
import traceback
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "xmfnet"))  # synthetic batches of the trainer's contract


def _device() -> torch.device:
    if not torch.cuda.is_available():
        raise RuntimeError("no CUDA device")
    return torch.device("cuda", 0)


def stage_device() -> dict:
    from xmfnet.train import amp_dtype

    dev = _device()
    return {"name": torch.cuda.get_device_name(dev), "capability": list(torch.cuda.get_device_capability(dev)),
            "torch": torch.__version__, "cuda": torch.version.cuda,
            "amp_auto": str(amp_dtype("auto", dev))}


def _trainer(preset: str, mode: str, amp: str, batch: int):
    from xmf_helpers import make_batch

    from xmfnet import LoopSpec, ModelSpec, RecipeSpec, RunSpec, build, get_config

    cfg = get_config(preset)
    options = (("render_radius", 0.02),) if mode == "weak" else ()
    data = make_batch(batch, n_partial=cfg.num_points, n_gt=2048, image_size=cfg.image_size, seed=1)
    tr = build(RunSpec(model=ModelSpec(config=cfg),
                       recipe=RecipeSpec(mode=mode, options=options + (("amp", amp), ("batch_size", batch))),
                       loop=LoopSpec(device=str(_device()), progress=False)),
               batches=[data]).trainer
    return tr, {k: (v.to(tr.device) if isinstance(v, torch.Tensor) else v) for k, v in data.items()}


def _time_steps(tr, batch, steps: int) -> tuple[float, list[dict]]:
    torch.cuda.synchronize()
    t0 = time.perf_counter()
    logs = [tr.train_step_tensors(batch) for _ in range(steps)]
    torch.cuda.synchronize()
    return (time.perf_counter() - t0) / steps, logs


def _syncs(tr, batch) -> int:
    """Host syncs CUDA reports during one step (after warm-up)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            tr.train_step_tensors(batch)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


def stage_steps() -> dict:
    out = {}
    for preset, mode in (("small", "supervised"), ("small-weak", "weak")):
        for amp in ("bf16", "fp16"):
            key = f"{mode}-{amp}"
            try:
                tr, batch = _trainer(preset, mode, amp, 8)
                for _ in range(4):  # warm-up, both weak phases
                    tr.train_step_tensors(batch)
                step_s, logs = _time_steps(tr, batch, 10)
                values = [{k: v.item() for k, v in log.items()} for log in logs]
                out[key] = {"ok": all(math.isfinite(v["loss"]) for v in values), "step_s": step_s,
                            "last_loss": values[-1]["loss"], "host_syncs_per_step": _syncs(tr, batch),
                            "scaler": tr.scaler.is_enabled()}
            except Exception as e:  # each combination on its own
                out[key] = {"ok": False, "error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()[-2000:]}
    return out


def stage_paper() -> dict:
    from vipcdata.streaming.collate import transport_fields
    from vipcdata.streaming.transport import layout_bytes

    out = {}
    for b in (32, 128):
        try:
            torch.cuda.empty_cache()
            tr, batch = _trainer("paper", "supervised", "bf16", b)
            for _ in range(2):
                tr.train_step_tensors(batch)
            torch.cuda.reset_peak_memory_stats()
            step_s, _ = _time_steps(tr, batch, 5)
            contract = sum(v.numel() * v.element_size() for v in batch.values() if isinstance(v, torch.Tensor))
            out[f"B{b}"] = {"ok": True, "step_s": step_s, "samples_per_s": b / step_s,
                            "peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30,
                            "h2d_bytes_uint8_transport": layout_bytes(transport_fields(b, 2048, 2048, 224, 224)),
                            "h2d_bytes_float_contract": contract}
            del tr, batch
        except Exception as e:
            out[f"B{b}"] = {"ok": False, "error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()[-2000:]}
    return out


def stage_fps() -> dict:
    """FPS on CUDA (captured graph) against the plain loop on CUDA and the CPU kernel: the same
    indices; and the time of each on the paper's sizes (B=32, 3,500 -> 2,048 points)."""
    from xmfnet import ops

    dev = _device()
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(32, 3500, 3, generator=g)
    cpu_idx = ops.sample_farthest_points(pts, 2048)[1]
    p = pts.to(dev)
    graph_idx = ops.sample_farthest_points(p, 2048)[1]
    loop_idx = torch.empty_like(graph_idx)
    ops._farthest_point_loop(p, torch.zeros(32, dtype=torch.long, device=dev), loop_idx)
    times = {}
    for name, fn in (("graph", lambda: ops.sample_farthest_points(p, 2048)),
                     ("loop", lambda: ops._farthest_point_loop(p, torch.zeros(32, dtype=torch.long, device=dev),
                                                               torch.empty_like(loop_idx)))):
        fn()
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(5):
            fn()
        torch.cuda.synchronize()
        times[name] = (time.perf_counter() - t0) / 5
    same = torch.equal(graph_idx.cpu(), loop_idx.cpu()) and torch.equal(graph_idx.cpu(), cpu_idx)
    return {"indices": {"ok": same, "graph_vs_loop": torch.equal(graph_idx.cpu(), loop_idx.cpu()),
                        "graph_vs_cpu": torch.equal(graph_idx.cpu(), cpu_idx),
                        "graph_s": times["graph"], "loop_s": times["loop"],
                        "graphs_failed": len(ops._FPS_GRAPH_FAILED)}}


def stage_loader(shards: Path) -> dict:
    """The loaders converting on the GPU (pinned copies out of the slots, asynchronous copies):
    the same batches as converting on the CPU, and the time per batch of each."""
    from vipcdata.loaders import ShardStream, StreamConfig, make_loader
    from vipcdata.pairs import PairConfig

    dev = _device()
    stream = ShardStream(str(shards / "train.json"), StreamConfig(batch_size=8, pairs=PairConfig(points=2048)),
                         rank=0, world_size=1)
    result = {}
    batches = {}
    for name, device in (("cpu_convert", None), ("gpu_convert", dev)):
        loader = make_loader(stream, num_workers=2, device=device)
        t0 = time.perf_counter()
        got = [{k: v.to(dev) for k, v in b.items() if isinstance(v, torch.Tensor)}
               for b in itertools.islice(loader, 50)]
        torch.cuda.synchronize()
        result[f"{name}_s_per_batch"] = (time.perf_counter() - t0) / max(len(got), 1)
        batches[name] = got
    a, b = batches["cpu_convert"], batches["gpu_convert"]
    same = len(a) == len(b) > 0 and all(x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
                                        for x, y in zip(a, b))
    return {"batches": {"ok": same, "count": len(a), **result}}


def summary(out: Path) -> dict:
    result = {}
    for f in sorted(out.glob("*.json")):
        if f.name != "summary.json":
            try:
                result[f.stem] = json.loads(f.read_text())
            except ValueError as e:
                result[f.stem] = {"ok": False, "error": f"unreadable: {e}"}
    status = {}
    for line in (out / "stages.txt").read_text().splitlines() if (out / "stages.txt").exists() else []:
        name, rc = line.split()
        status[name] = int(rc)
    result["stage_exit_codes"] = status
    (out / "summary.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    lines = ["# GPU check", "", "| stage | exit code |", "|---|---:|"]
    lines += [f"| {k} | {v} |" for k, v in status.items()]
    for name in ("device", "fps", "steps", "paper", "loader"):
        if name in result:
            lines += ["", f"## {name}", "", "```json", json.dumps(
                {k: ({kk: vv for kk, vv in v.items() if kk != "trace"} if isinstance(v, dict) else v)
                 for k, v in result[name].items()}, indent=1), "```"]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return result


STAGES = {"device": stage_device, "fps": stage_fps, "steps": stage_steps, "paper": stage_paper}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("stage", choices=[*STAGES, "loader", "summary"])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--shards", type=Path, help="loader: a folder with train.json")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if args.stage == "summary":
        summary(args.out)
        return
    result = stage_loader(args.shards) if args.stage == "loader" else STAGES[args.stage]()
    (args.out / f"{args.stage}.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(json.dumps(result, indent=1)[:4000])
    bad = [k for k, v in result.items() if isinstance(v, dict) and v.get("ok") is False]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
