"""The stages of tools/gpu/check.sh, one per process (a stage that fails or crashes leaves the
others' results): ``python tools/gpu/check.py STAGE --out DIR`` writes DIR/STAGE.json, and
``summary --work DIR --out OUT`` gathers every stage's outcome, JSON and log into
OUT/summary.json, OUT/summary.md and OUT/stages.log (the device tool returns 8 files at most).

Stages:
    env         Python, torch and CUDA, where each carried package was imported from (the
                scratch --target folder on the device) and the GL renderer an EGL context gets.
    device      (CUDA) the GPU, its compute capability and what ``--amp auto`` picks on it.
    fps         (CUDA) farthest point sampling on CUDA (a replayed graph) gives the indices of
                the loop and of the CPU kernel; the time of graph and loop.
    steps       (CUDA) supervised and weak training steps of the small presets in bf16 and in
                fp16 with GradScaler: losses finite, the host syncs CUDA reports for a
                non-logging step (``torch.cuda.set_sync_debug_mode``), step time.
    paper       (CUDA) the paper preset's supervised step time and peak memory at B=32 and
                B=128, bf16 and fp16, and the bytes a batch sends host -> device in the
                loaders' uint8 transport form beside the float contract form.
    loader      (with --shards) pairs/s of the loaders converting on the CPU and, with CUDA, on
                the GPU from pinned copies, which must give the same batches.
Data stages (generation, training under torchrun, evaluation, EGL rendering) run from the shell
script itself. Without CUDA the shell script skips the CUDA stages; called directly, they stop
with "no CUDA device".
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import math
import os
import platform
import sys
import time
import traceback
import warnings
from pathlib import Path

# The packages tools/gpu/payload.py carries to the device, by import name.
CARRIED_MODULES = ("webdataset", "braceexpand", "trimesh", "embreex", "manifold3d", "pyrender", "OpenGL",
                   "pyglet", "freetype")
LOG_TAIL = 60  # lines of each stage's log in stages.log


def _device():
    import torch

    if not torch.cuda.is_available():
        raise RuntimeError("no CUDA device")
    return torch.device("cuda", 0)


def _error(e: Exception) -> dict:
    return {"ok": False, "error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()[-2000:]}


def stage_env() -> dict:
    """What the run imports from where, and which GL renderer pyrender's EGL context gets (on
    the device: the NVIDIA driver through the carried glvnd loaders)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # as vipcdata's renderer, before OpenGL loads
    import torch

    out = {"python": platform.python_version(), "pyopengl_platform": os.environ["PYOPENGL_PLATFORM"],
           "torch": torch.__version__, "torch_cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available()}
    modules = {}
    for name in CARRIED_MODULES:
        try:
            m = importlib.import_module(name)
            modules[name] = {"version": getattr(m, "__version__", None), "file": m.__file__}
        except Exception as e:  # each module on its own: the summary names every missing one
            modules[name] = _error(e)
    out["modules"] = modules
    try:
        import pyrender
        from OpenGL import GL

        r = pyrender.OffscreenRenderer(64, 64)
        try:
            out["gl"] = {"ok": True, "vendor": GL.glGetString(GL.GL_VENDOR).decode(),
                         "renderer": GL.glGetString(GL.GL_RENDERER).decode(),
                         "version": GL.glGetString(GL.GL_VERSION).decode()}
        finally:
            r.delete()
    except Exception as e:
        out["gl"] = _error(e)
    return out


def stage_device() -> dict:
    import torch

    from xmfnet.train import amp_dtype

    dev = _device()
    return {"name": torch.cuda.get_device_name(dev), "capability": list(torch.cuda.get_device_capability(dev)),
            "torch": torch.__version__, "cuda": torch.version.cuda,
            "amp_auto": str(amp_dtype("auto", dev))}


def _trainer(preset: str, mode: str, amp: str, batch: int):
    import torch

    from xmfnet import LoopSpec, ModelSpec, RecipeSpec, RunSpec, build, get_config
    from xmfnet.synthetic import make_batch

    cfg = get_config(preset)
    options = (("render_radius", 0.02),) if mode == "weak" else ()
    data = make_batch(batch, n_partial=cfg.num_points, n_gt=2048, image_size=cfg.image_size, seed=1)
    tr = build(RunSpec(model=ModelSpec(config=cfg),
                       recipe=RecipeSpec(mode=mode, options=options + (("amp", amp), ("batch_size", batch))),
                       loop=LoopSpec(device=str(_device()), progress=False)),
               batches=[data]).trainer
    return tr, {k: (v.to(tr.device) if isinstance(v, torch.Tensor) else v) for k, v in data.items()}


def _time_steps(tr, batch, steps: int) -> tuple[float, list[dict]]:
    import torch

    torch.cuda.synchronize()
    t0 = time.perf_counter()
    logs = [tr.train_step_tensors(batch) for _ in range(steps)]
    torch.cuda.synchronize()
    return (time.perf_counter() - t0) / steps, logs


def _syncs(tr, batch) -> int:
    """Host syncs CUDA reports during one step (after warm-up)."""
    import torch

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
                out[key] = _error(e)
    return out


def stage_paper() -> dict:
    import torch

    from vipcdata.streaming.collate import transport_fields
    from vipcdata.streaming.transport import layout_bytes

    out = {}
    for b in (32, 128):
        for amp in ("bf16", "fp16"):
            key = f"B{b}-{amp}"
            try:
                torch.cuda.empty_cache()
                tr, batch = _trainer("paper", "supervised", amp, b)
                for _ in range(2):
                    tr.train_step_tensors(batch)
                torch.cuda.reset_peak_memory_stats()
                step_s, logs = _time_steps(tr, batch, 5)
                contract = sum(v.numel() * v.element_size() for v in batch.values() if isinstance(v, torch.Tensor))
                out[key] = {"ok": math.isfinite(logs[-1]["loss"].item()), "step_s": step_s,
                            "samples_per_s": b / step_s,
                            "peak_memory_gib": torch.cuda.max_memory_allocated() / 2**30,
                            "h2d_bytes_uint8_transport": layout_bytes(transport_fields(b, 2048, 2048, 224, 224)),
                            "h2d_bytes_float_contract": contract}
                del tr, batch
            except Exception as e:
                out[key] = _error(e)
    return out


def stage_fps() -> dict:
    """FPS on CUDA (captured graph) against the plain loop on CUDA and the CPU kernel: the same
    indices; and the time of each on the paper's sizes (B=32, 3,500 -> 2,048 points)."""
    import torch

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
    """Pairs/s out of the loaders into the GPU (or, without one, into the host): converting on the
    CPU, and with CUDA converting on the GPU from pinned copies (asynchronous copies), which must
    give the same batches. The time includes the workers' start, as a training epoch's does."""
    import torch

    from vipcdata.loaders import ShardStream, StreamConfig, make_loader
    from vipcdata.pairs import PairConfig

    batch_size = 8
    dev = torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu")
    stream = ShardStream(str(shards / "train.json"),
                         StreamConfig(batch_size=batch_size, pairs=PairConfig(points=2048)), rank=0, world_size=1)
    result = {"target": str(dev)}
    batches = {}
    ways = (("cpu_convert", None), ("gpu_convert", dev)) if dev.type == "cuda" else (("cpu_convert", None),)
    for name, device in ways:
        loader = make_loader(stream, num_workers=2, device=device)
        t0 = time.perf_counter()
        got = [{k: v.to(dev) for k, v in b.items() if isinstance(v, torch.Tensor)}
               for b in itertools.islice(loader, 50)]
        if dev.type == "cuda":
            torch.cuda.synchronize()
        seconds = time.perf_counter() - t0
        result[name] = {"batches": len(got), "s_per_batch": seconds / max(len(got), 1),
                        "pairs_per_s": len(got) * batch_size / seconds}
        batches[name] = got
    if dev.type != "cuda":
        result["gpu_convert"] = {"skipped": "no CUDA device"}
        return {"batches": {"ok": len(batches["cpu_convert"]) > 0, **result}}
    a, b = batches["cpu_convert"], batches["gpu_convert"]
    same = len(a) == len(b) > 0 and all(x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)
                                        for x, y in zip(a, b))
    return {"batches": {"ok": same, **result}}


def _stage_rows(work: Path) -> list[dict]:
    """work/stages.tsv: one line per stage, NAME, exit code (or '-' when skipped), seconds, note."""
    rows = []
    path = work / "stages.tsv"
    for line in path.read_text().splitlines() if path.exists() else []:
        name, rc, seconds, note = (line.split("\t") + [""] * 4)[:4]
        status = "skipped" if rc == "-" else "ok" if rc == "0" else "timed out" if rc == "124" else "failed"
        rows.append({"name": name, "status": status, "exit_code": None if rc == "-" else int(rc),
                     "seconds": int(seconds or 0), "note": note})
    return rows


def _brief(value):
    """A stage's JSON without its tracebacks, for the Markdown."""
    if isinstance(value, dict):
        return {k: _brief(v) for k, v in value.items() if k != "trace"}
    return value


def summary(work: Path, out: Path) -> dict:
    """Every stage of a run in three files of ``out``: summary.json (outcome, exit code, seconds
    and JSON of each stage, and the Markdown tables the stages wrote), summary.md (the same,
    for reading) and stages.log (the last lines of each stage's log)."""
    rows = _stage_rows(work)
    results = {}
    for f in sorted(work.glob("*.json")):
        try:
            results[f.stem] = json.loads(f.read_text())
        except ValueError as e:
            results[f.stem] = {"ok": False, "error": f"{f.name} unreadable: {e}"}
    tables = {f.stem: f.read_text() for f in sorted(work.glob("*.md"))}
    for row in rows:  # a stage that wrote no JSON of its own failed a JSON-writing one's check
        bad = [k for k, v in results.get(row["name"], {}).items() if isinstance(v, dict) and v.get("ok") is False]
        if bad and row["status"] == "ok":
            row["status"], row["note"] = "failed", f"not ok: {', '.join(bad)}"
    out.mkdir(parents=True, exist_ok=True)
    result = {"stages": rows, "results": results, "tables": tables}
    (out / "summary.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    lines = ["# GPU check", "", "| stage | outcome | exit code | seconds | note |", "|---|---|---:|---:|---|"]
    lines += [f"| {r['name']} | {r['status']} | {'' if r['exit_code'] is None else r['exit_code']} | "
              f"{r['seconds']} | {r['note']} |" for r in rows]
    for name, value in results.items():
        lines += ["", f"## {name}", "", "```json", json.dumps(_brief(value), indent=1), "```"]
    for name, text in tables.items():
        lines += ["", f"## {name}", "", text.rstrip()]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    logs = []
    for r in rows:
        log = work / f"{r['name']}.log"
        tail = log.read_text(errors="replace").splitlines()[-LOG_TAIL:] if log.exists() else []
        logs += [f"== {r['name']} ({r['status']}) {r['note']}".rstrip(), *tail, ""]
    (out / "stages.log").write_text("\n".join(logs))
    return result


STAGES = {"env": stage_env, "device": stage_device, "fps": stage_fps, "steps": stage_steps, "paper": stage_paper}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("stage", choices=[*STAGES, "loader", "summary"])
    ap.add_argument("--out", type=Path, required=True, help="a stage's folder for STAGE.json; summary: where its "
                                                            "three files go")
    ap.add_argument("--work", type=Path, help="summary: the stages' folder (stages.tsv, STAGE.json/.md/.log)")
    ap.add_argument("--shards", type=Path, help="loader: a folder with train.json")
    args = ap.parse_args()
    if args.stage == "summary":
        if args.work is None:
            ap.error("summary needs --work")
        summary(args.work, args.out)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    if args.stage == "loader" and args.shards is None:
        ap.error("loader needs --shards")
    result = stage_loader(args.shards) if args.stage == "loader" else STAGES[args.stage]()
    (args.out / f"{args.stage}.json").write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(json.dumps(_brief(result), indent=1)[:4000])
    bad = [k for k, v in result.items() if isinstance(v, dict) and v.get("ok") is False]
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
