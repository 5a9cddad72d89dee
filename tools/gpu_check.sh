#!/usr/bin/env bash
# The device check for a session that is lent a GPU (not yet run on one): rendering with EGL,
# the training benchmark's CUDA column, and a short bf16 training run and evaluation on CUDA, in one
# short script. Needs a Python whose torch has CUDA (PY=...); writes under $OUT (default gpu_check).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
OUT=${OUT:-gpu_check}
mkdir -p "$OUT"
$PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA'; print(torch.cuda.get_device_name())"
$PY tools/bench_generate.py --repeats 3 --markdown | tee "$OUT/bench_generate.md"
$PY tools/bench_train.py --repeats 3 --json "$OUT/bench_train.json" | tee "$OUT/bench_train.txt"
$PY -m vipcdata.cli generate --procedural all:3 --out "$OUT/data" --workers 4 --no-progress
$PY -m vipcdata.cli shard --src "$OUT/data" --out "$OUT/shards" --workers 4 --no-progress
$PY -m xmfnet.cli train --shards "$OUT/shards" --out "$OUT/run" --preset paper --batch-size 16 \
  --epochs 1 --max-steps 10 --device cuda --amp bf16 --workers 4 --no-progress
$PY -m xmfnet.cli eval --checkpoint "$OUT/run/checkpoints/last.pt" --shards "$OUT/shards" \
  --device cuda --out "$OUT/eval" | tee "$OUT/eval.md"
