"""Worker for test_xmf_ddp.py, run by torchrun: trains the small model on a rank-specific
synthetic shard (validating every epoch) and saves this rank's final parameters to OUT/ranks/rank<R>.pt."""

import sys
from pathlib import Path

import torch

from xmfnet import TrainConfig, Trainer, get_config
from xmfnet.distributed import shutdown_distributed
from xmfnet.synthetic import make_batch


def val_batches() -> list[dict]:
    """All validation batches of the run; rank r scores batches r, r + world, ..."""
    return [make_batch(2, seed=7000 + i) for i in range(4)]


def main(out: str) -> None:
    trainer = Trainer(get_config("small"), TrainConfig(epochs=2, milestones=(1,)), out, progress=False)
    rank, world = trainer.ctx.rank, trainer.ctx.world_size
    init = {k: v.clone() for k, v in trainer.model.named_parameters()}

    def shard(epoch: int):  # different data on every rank and epoch
        return [make_batch(2, seed=1000 * epoch + 10 * rank + i) for i in range(2)]

    def val(epoch: int):  # each rank's share of the validation pairs (see val_batches)
        return val_batches()[rank::world]

    trainer.fit(shard, val_data=val)
    ranks = Path(out) / "ranks"
    ranks.mkdir(parents=True, exist_ok=True)
    torch.save({"rank": rank, "world": world, "init": init, "lr": trainer.lr,
                "params": dict(trainer.model.named_parameters())}, ranks / f"rank{rank}.pt")
    shutdown_distributed()


if __name__ == "__main__":
    main(sys.argv[1])
