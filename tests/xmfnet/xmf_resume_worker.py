"""Worker for the resume tests of test_xmf_ddp.py, run by torchrun (one or two simulated
nodes). ``OUT PHASE``: ``stop`` trains the small model for 3 steps (mid-epoch 2) and stops with
a checkpoint; ``resume`` and ``full`` call ``run_training`` (which resumes from OUT's
checkpoint when rank 0 has one) to the end of epoch 2. Every rank then saves its parameters,
buffers and counters to OUT/ranks/PHASE-rank<R>.pt."""

import sys
from pathlib import Path

import torch
from xmf_helpers import make_batch

from xmfnet import TrainConfig, Trainer, get_config
from xmfnet.distributed import shutdown_distributed
from xmfnet.train import run_training

CONFIG = TrainConfig(epochs=2, milestones=(1,))


def main(out: str, phase: str) -> None:
    model_config = get_config("small")

    def shard(epoch: int):  # different data on every rank and epoch
        import torch.distributed as dist

        rank = dist.get_rank() if dist.is_initialized() else 0
        return [make_batch(2, seed=1000 * epoch + 10 * rank + i) for i in range(2)]

    if phase == "stop":
        trainer = Trainer(model_config, CONFIG, out, progress=False)
        trainer.fit(shard, max_steps=3)
    else:
        trainer = run_training(model_config, CONFIG, shard, out, progress=False)
    ranks = Path(out) / "ranks"
    ranks.mkdir(parents=True, exist_ok=True)
    torch.save({"rank": trainer.ctx.rank, "step": trainer.step, "epoch": trainer.epoch,
                "state": trainer.model.state_dict()}, ranks / f"{phase}-rank{trainer.ctx.rank}.pt")
    shutdown_distributed()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
