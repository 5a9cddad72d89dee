"""Worker for the resume tests of test_xmf_ddp.py, run by torchrun (one or two simulated
nodes). ``OUT PHASE``: ``stop`` trains the small model for 4 steps (mid-epoch 2 of 3 batches
each) and stops with a checkpoint; ``resume`` and ``full`` call ``xmfnet.run.run_training`` (which
resumes from OUT's checkpoint when rank 0 has one) to the end of epoch 2; ``kill`` does too with a
checkpoint every 2 steps, and on torchrun's first attempt rank 1 kills itself (SIGKILL) after
step 5, mid-epoch, for torchrun ``--max-restarts 1`` to restart the job. Every rank then saves its parameters,
buffers and counters to OUT/ranks/PHASE-rank<R>.pt."""

import dataclasses
import os
import signal
import sys
from pathlib import Path

import torch

from xmfnet import LoopSpec, ModelSpec, RecipeSpec, RunSpec, get_config, run_training
from xmfnet.distributed import shutdown_distributed
from xmfnet.synthetic import make_batch


def main(out: str, phase: str) -> None:
    model_config = get_config("small")

    def shard(epoch: int):  # different data on every rank and epoch
        import torch.distributed as dist

        rank = dist.get_rank() if dist.is_initialized() else 0
        batches = [make_batch(2, seed=1000 * epoch + 10 * rank + i) for i in range(3)]
        for i, batch in enumerate(batches):
            # (epoch 1, batch 2) is asked for once step 5 is done (and step 4's checkpoint saved)
            if (phase == "kill" and rank == 1 and (epoch, i) == (1, 2)
                    and os.environ.get("TORCHELASTIC_RESTART_COUNT") == "0"):
                os.kill(os.getpid(), signal.SIGKILL)
            yield batch

    resumed_at = None
    loop, options = LoopSpec(out=out, progress=False), {"epochs": 2, "milestones": (1,)}
    if phase == "stop":
        # (a fresh folder: nothing to resume)
        trainer = run_training(RunSpec(model=ModelSpec(config=model_config), recipe=RecipeSpec(options=options),
                                       loop=dataclasses.replace(loop, max_steps=4)), shard).trainer
    else:
        if phase == "kill":
            options["checkpoint_every"] = 2
        last = Path(out) / "checkpoints" / "last.pt"  # (rank 0's node: where the run resumes from)
        resumed_at = torch.load(last, weights_only=True)["step"] if last.exists() else None
        trainer = run_training(RunSpec(model=ModelSpec(config=model_config), recipe=RecipeSpec(options=options),
                                       loop=loop), shard).trainer
    ranks = Path(out) / "ranks"
    ranks.mkdir(parents=True, exist_ok=True)
    torch.save({"rank": trainer.ctx.rank, "step": trainer.step, "epoch": trainer.epoch, "resumed_at": resumed_at,
                "state": trainer.model.state_dict()}, ranks / f"{phase}-rank{trainer.ctx.rank}.pt")
    shutdown_distributed()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
