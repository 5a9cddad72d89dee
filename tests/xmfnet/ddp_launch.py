"""Launching torchrun for the multi-process tests: one node (``--standalone``) or a node of a
simulated multi-node job on 127.0.0.1, always under a timeout (a hang fails the test)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def env() -> dict[str, str]:
    """The test environment for torchrun children: this checkout and the test helpers first on
    PYTHONPATH, one thread per process (exact equality across runs needs the same count), no GPU."""
    e = dict(os.environ)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HERE), e.get("PYTHONPATH", "")])
    e["OMP_NUM_THREADS"] = "1"
    e["CUDA_VISIBLE_DEVICES"] = ""
    return e


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_args(nproc: int = 2, nodes: int = 1, node_rank: int = 0, port: int | None = None,
                  extra: tuple[str, ...] = ()) -> list[str]:
    """``python -m torch.distributed.run`` with ``nproc`` processes on this node; with
    ``nodes`` > 1 this is node ``node_rank`` of a static rendezvous at 127.0.0.1:``port``."""
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", *extra]
    if nodes == 1:
        return cmd + ["--standalone"]
    return cmd + [f"--nnodes={nodes}", f"--node_rank={node_rank}", "--master_addr=127.0.0.1",
                  f"--master_port={port}"]


def run(cmd: list[str], cwd, timeout: float) -> subprocess.CompletedProcess:
    """Run one launcher; a timeout raises (the test fails) after killing it."""
    return subprocess.run(cmd, env=env(), cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from /proc), children before grandchildren."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


def run_nodes(per_node: list[list[str]], cwd, timeout: float) -> list[subprocess.CompletedProcess]:
    """Start one launcher per simulated node at once and wait for all, under one timeout:
    on expiry every launcher and its workers are killed and ``TimeoutError`` names the hang."""
    procs = [subprocess.Popen(cmd, env=env(), cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True) for cmd in per_node]
    results, deadline = [], time.monotonic() + timeout
    try:
        for p in procs:
            out, err = p.communicate(timeout=max(1.0, deadline - time.monotonic()))
            results.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    except subprocess.TimeoutExpired:
        for p in procs:  # torchrun starts its workers in sessions of their own
            for pid in _descendants(p.pid) + [p.pid]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        tails = []
        for p in procs:
            out, err = p.communicate()
            tails.append((out or "")[-1500:] + (err or "")[-1500:])
        raise TimeoutError(f"the nodes did not finish within {timeout} s (a hang):\n" + "\n---\n".join(tails))
    return results
