import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from xmf_helpers import assert_same_epoch_means

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def test_torchrun_two_processes_gloo_keeps_replicas_equal(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HERE), env.get("PYTHONPATH", "")])
    env["OMP_NUM_THREADS"] = "1"
    env.pop("CUDA_VISIBLE_DEVICES", None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(HERE / "xmf_ddp_worker.py"), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    r0 = torch.load(tmp_path / "ranks" / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "ranks" / "rank1.pt", weights_only=True)
    assert (r0["world"], r1["world"], r0["rank"], r1["rank"]) == (2, 2, 0, 1)
    assert r0["lr"] == r1["lr"] == 1e-4
    for name, p in r0["params"].items():
        # the ranks saw different batches: equality needs gradient averaging
        assert torch.equal(p, r1["params"][name]), name
    assert any(not torch.equal(p, r0["init"][n]) for n, p in r0["params"].items())

    # rank 0 alone wrote the log: one record per step and epoch, and one checkpoint
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"] == [1, 2, 3, 4]
    assert [r["epoch"] for r in records if r["kind"] == "epoch"] == [1, 2]
    ckpt = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=True)
    assert ckpt["world_size"] == 2 and len(ckpt["rng"]["augment"]) == 2
    assert not torch.equal(ckpt["rng"]["augment"][0], ckpt["rng"]["augment"][1])
    for name, p in r0["params"].items():
        assert torch.equal(ckpt["model"][name], p)

    # the validation numbers of the last epoch are those of the saved checkpoint, evaluated in
    # one process (not of a mix of each rank's own BatchNorm statistics)
    from xmf_ddp_worker import val_batches

    from xmfnet.evaluate import evaluate_model
    from xmfnet.inference import load_model

    model = load_model(tmp_path / "checkpoints" / "last.pt", "cpu")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' count: same kernels, same bits
    try:
        summary = evaluate_model(model, val_batches(), baseline=False).summary()
    finally:
        torch.set_num_threads(threads)
    last = [r for r in records if r["kind"] == "epoch"][-1]
    assert last["val_pairs"] == 8
    assert (last["val_cd"], last["val_fscore"]) == (summary["mean"]["cd"], summary["mean"]["fscore"])


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def _ranks(out: Path, phase: str) -> list[dict]:
    return [torch.load(p, weights_only=True) for p in sorted((out / "ranks").glob(f"{phase}-rank*.pt"))]


def test_resume_on_two_nodes_when_only_rank0_has_the_checkpoint(tmp_path):
    """Two simulated nodes, each with its own node-local --out: rank 0 stops mid-epoch and
    writes the checkpoint on node 0 only. The resumed run must neither hang nor mix fresh and
    resumed ranks: both ranks take rank 0's state and end bit-identical to an uninterrupted
    2-rank run."""
    from ddp_launch import free_port, run_nodes, torchrun_args

    worker = str(HERE / "xmf_resume_worker.py")
    node = [tmp_path / "node0", tmp_path / "node1"]
    full = tmp_path / "full"
    # the interrupted run (one node suffices to write node 0's checkpoint) beside the uninterrupted one
    stop_full = run_nodes([torchrun_args(2) + [worker, str(node[0]), "stop"],
                           torchrun_args(2) + [worker, str(full), "full"]], tmp_path, timeout=300)
    for proc in stop_full:
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (node[0] / "checkpoints" / "last.pt").exists() and not node[1].exists()

    port = free_port()
    procs = run_nodes([torchrun_args(1, nodes=2, node_rank=r, port=port) + [worker, str(node[r]), "resume"]
                       for r in (0, 1)], tmp_path, timeout=240)
    for proc in procs:
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    (r0,), (r1,) = _ranks(node[0], "resume"), _ranks(node[1], "resume")
    reference = {r["rank"]: r for r in _ranks(full, "full")}
    assert (r0["rank"], r1["rank"]) == (0, 1)
    assert r0["step"] == r1["step"] == reference[0]["step"] == 6
    for got, rank in ((r0, 0), (r1, 1)):  # parameters and each rank's own buffers
        for name, value in reference[rank]["state"].items():
            assert torch.equal(got["state"][name], value), (rank, name)
    assert not (node[1] / "checkpoints").exists()  # rank 1 never writes
    # epoch 2, split by the stop, reports the means over both ranks and all its steps
    assert_same_epoch_means(_records(full), _records(node[0]))


def test_rank_killed_mid_epoch_resumes_from_the_step_checkpoint_bit_identical(tmp_path):
    """--checkpoint-every 2 under torchrun --max-restarts 1: rank 1 is SIGKILLed after step 5
    (mid-epoch 2, one step after the step-4 checkpoint); torchrun restarts both ranks, which
    resume from step 4 and end with the weights of an uninterrupted run."""
    from ddp_launch import run_nodes, torchrun_args

    worker = str(HERE / "xmf_resume_worker.py")
    kill, full = tmp_path / "kill", tmp_path / "full"
    procs = run_nodes([torchrun_args(2, extra=("--max-restarts=1",)) + [worker, str(kill), "kill"],
                       torchrun_args(2) + [worker, str(full), "full"]], tmp_path, timeout=400)
    for proc in procs:
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "exitcode: -9" in procs[0].stderr  # rank 1 was killed, and the restart finished
    got = {r["rank"]: r for r in _ranks(kill, "kill")}
    reference = {r["rank"]: r for r in _ranks(full, "full")}
    records = _records(kill)
    assert [r["step"] for r in records if r["kind"] == "step"] == [1, 2, 3, 4, 5, 6]  # 5 redone once
    assert_same_epoch_means(_records(full), records)
    assert got[0]["resumed_at"] == 4  # the mid-epoch step checkpoint, not epoch 1's (step 3)
    for rank in (0, 1):
        assert got[rank]["step"] == 6
        for name, value in reference[rank]["state"].items():
            assert torch.equal(got[rank]["state"][name], value), (rank, name)
