#!/usr/bin/env bash
# The device check for a session that is lent a GPU (one GPU, under 10 minutes; not yet run on
# one). CUDA checks first, EGL rendering last; every stage runs on its own under a timeout and
# a failing stage does not stop the others. Results: $OUT/<stage>.json / .txt / .md, each
# stage's exit code in $OUT/stages.txt, and $OUT/summary.json + $OUT/summary.md.
# Needs a Python whose torch has CUDA (PY=...); writes under $OUT (default gpu_check).
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
OUT=${OUT:-gpu_check}
mkdir -p "$OUT"
: > "$OUT/stages.txt"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}

stage() {  # stage NAME SECONDS COMMAND...: run, log, record the exit code, go on
  local name=$1 limit=$2
  shift 2
  echo "== $name" >&2
  timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1
  local rc=$?
  echo "$name $rc" >> "$OUT/stages.txt"
  tail -n 5 "$OUT/$name.txt" >&2
}

# CUDA: device, training steps (supervised / weak x bf16 / fp16 with GradScaler, host syncs),
# the paper preset at B=32 and B=128 (step time, peak memory, host->device bytes)
stage device 60 $PY tools/gpu_check.py device --out "$OUT"
stage fps 90 $PY tools/gpu_check.py fps --out "$OUT"
stage steps 150 $PY tools/gpu_check.py steps --out "$OUT"
stage paper 150 $PY tools/gpu_check.py paper --out "$OUT"
# The training benchmark on CUDA only (the CPU columns are not the device's business)
stage bench_train 120 $PY tools/bench_train.py --repeats 3 --devices cuda --json "$OUT/bench_train.json"
# Data for the CLI stages: small, made on the CPU
stage data 120 bash -c "$PY -m vipcdata.cli generate --procedural all:2 --out '$OUT/data' --workers 4 --no-progress &&
  $PY -m vipcdata.cli shard --src '$OUT/data' --out '$OUT/shards' --workers 4 --no-progress"
stage loader 90 $PY tools/gpu_check.py loader --shards "$OUT/shards" --out "$OUT"
# The CLI on CUDA under torchrun (one process: its environment, the device choice, the step
# checkpoints; NCCL between ranks needs a second GPU), then the evaluation of what it wrote
stage train_torchrun 150 $PY -m torch.distributed.run --standalone --nproc_per_node 1 -m xmfnet.cli train \
  --shards "$OUT/shards" --out "$OUT/run" --preset paper --batch-size 8 --epochs 1 --max-steps 10 \
  --checkpoint-every 5 --device cuda --amp auto --workers 4 --no-progress
stage eval 120 $PY -m torch.distributed.run --standalone --nproc_per_node 1 -m xmfnet.cli eval \
  --checkpoint "$OUT/run/checkpoints/last.pt" --shards "$OUT/shards" --split train --device cuda --out "$OUT/eval"
# EGL rendering speed, last: a failure here cannot stop the CUDA checks
stage egl 120 bash -c "$PY tools/bench_generate.py --repeats 3 --markdown > '$OUT/bench_generate.md'"

$PY tools/gpu_check.py summary --out "$OUT"
cat "$OUT/summary.md"
