"""torchrun worker of test_loaders.py: stream an epoch on every rank with an all_reduce per batch.

Usage: python -m torch.distributed.run --nproc_per_node=2 _shards_ddp.py MANIFEST OUT_DIR [ERRORS]
Each rank writes OUT_DIR/rank<r>.json: the batches it yielded, the (model, view) of each pair and
the shards it skipped (ERRORS=warn; default raise).
A rank with fewer batches than another would block forever in all_reduce (the test times out).
"""

import json
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from vipcdata.streaming.loaders import make_loader
from vipcdata.streaming.stream import ShardStream, StreamConfig
from vipcdata.streaming.pairs import PairConfig


def main(manifest: str, out: str, errors: str = "raise") -> None:
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    stream = ShardStream(manifest, StreamConfig(batch_size=3, buffer=8, errors=errors,
                                                pairs=PairConfig(points=64, image_size=32)))
    loader = make_loader(stream, num_workers=2)
    record = {"len": len(loader), "epochs": [], "skipped": []}
    for epoch in range(2):
        loader.set_epoch(epoch)
        pairs = []
        for batch in loader:
            total = torch.ones(1)
            dist.all_reduce(total)  # the DDP gradient sync stand-in: needs every rank
            assert total.item() == dist.get_world_size()
            pairs.append([[m, int(v)] for m, v in zip(batch["model"], batch["view_partial"])])
        record["epochs"].append(pairs)
        record["skipped"].append(loader.drain_skipped())
    Path(out, f"rank{rank}.json").write_text(json.dumps(record))
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main(*sys.argv[1:])
