#!/usr/bin/env bash
# The device check for a session that is lent a GPU (one GPU, one call of the device tool; not
# yet run on one). docs/CLUSTER.md ("The GPU check") says what each stage measures.
#
#   bash tools/gpu/check.sh prepare   # here: wheels into .whl/, EGL debs into .gl/, the checks
#                                     # (payload under 64 MiB), then the device `run` call to make
#   bash tools/gpu/check.sh check     # the checks and the call again, downloading nothing
#   bash tools/gpu/check.sh command [--part gl|install|stages]   # the call, or part of its command
#   bash tools/gpu/check.sh dry-run   # that call's command here: a fresh clone, a Python 3.12 venv
#                                     # of the device's packages, only the carried wheels, no GPU
#   bash tools/gpu/check.sh run       # the stages (what the call's command runs on the device)
#
# run: CUDA checks first, EGL rendering last; every stage runs on its own under a timeout, a
# failing stage does not stop the others, and no stage starts once GPU_CHECK_BUDGET seconds
# (default 300, the script's BUDGET line) are spent. Without CUDA the CUDA stages are skipped and say so; training and
# evaluation then run on the CPU. The stages work in a scratch folder; $OUT (default gpu_check)
# gets three files: summary.json, summary.md and stages.log (the device tool returns 8 at most).
set -uo pipefail
cd "$(dirname "$0")/../.."

case ${1:-} in
  prepare|check|command|dry-run) exec python3 tools/gpu/payload.py "$@" ;;
  run) ;;
  *) echo "usage: bash tools/gpu/check.sh prepare|check|command|dry-run|run (see the top of $0)" >&2; exit 2 ;;
esac

PY=${PY:-python3}
OUT=${OUT:-gpu_check}
# The stages' time limits and the budget are the device's, times GPU_CHECK_SCALE (the dry run's
# CPU stand-in on a shared machine of 2 cores is slower; a skipped CUDA stage costs nothing).
SCALE=${GPU_CHECK_SCALE:-1}
BUDGET=$((${GPU_CHECK_BUDGET:-300} * SCALE))  # tools/gpu/payload.py reads this default for the call's timeout
WORK=$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")  # data, runs, logs; kept with GPU_CHECK_KEEP=1
[ -n "${GPU_CHECK_KEEP:-}" ] || trap 'rm -rf "$WORK"' EXIT
mkdir -p "$OUT"
: > "$WORK/stages.tsv"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-4}
deadline=$((SECONDS + BUDGET))
CUDA=$($PY -c 'import torch; print("cuda" if torch.cuda.is_available() else "")' 2> "$WORK/torch.log") ||
  echo "cannot import torch with $PY: $(tail -n 1 "$WORK/torch.log")" >&2
DEV=${CUDA:-cpu}
echo "gpu_check: device ${DEV}, budget ${BUDGET}s, work folder $WORK" >&2

# stage NAME SECONDS [--cuda] COMMAND...: run it under min(SECONDS, what is left of the budget),
# its output in WORK/NAME.log, one line in WORK/stages.tsv (name, exit code, seconds, note: the
# NOTE variable); --cuda: skipped without CUDA
stage() {
  local name=$1 limit=$(($2 * SCALE)) left=$((deadline - SECONDS))
  shift 2
  if [ "$1" = --cuda ]; then
    shift
    if [ -z "$CUDA" ]; then
      printf '%s\t-\t0\tno CUDA device\n' "$name" >> "$WORK/stages.tsv"
      echo "== $name: skipped (no CUDA device)" >&2
      return
    fi
  fi
  if ((left < 10)); then
    printf '%s\t-\t0\tthe %ss budget was spent\n' "$name" "$BUDGET" >> "$WORK/stages.tsv"
    echo "== $name: skipped (budget spent)" >&2
    return
  fi
  ((limit > left)) && limit=$left
  echo "== $name (at most ${limit}s)" >&2
  local t0=$SECONDS
  timeout -k 10 "$limit" "$@" > "$WORK/$name.log" 2>&1  # -k: a stage that ignores TERM still ends
  local rc=$?
  printf '%s\t%s\t%s\t%s\n' "$name" "$rc" "$((SECONDS - t0))" "${NOTE:-}" >> "$WORK/stages.tsv"
  tail -n 5 "$WORK/$name.log" >&2
}

stage env 60 $PY tools/gpu/check.py env --out "$WORK"
# CUDA: device, training steps (supervised / weak x bf16 / fp16 with GradScaler, host syncs),
# the paper preset at B=32 and B=128 (step time, peak memory, host->device bytes)
stage device 30 --cuda $PY tools/gpu/check.py device --out "$WORK"
stage fps 60 --cuda $PY tools/gpu/check.py fps --out "$WORK"
stage steps 120 --cuda $PY tools/gpu/check.py steps --out "$WORK"
stage paper 150 --cuda $PY tools/gpu/check.py paper --out "$WORK"
# The training benchmark on CUDA only (the CPU columns are not the device's business)
stage bench_train 90 --cuda $PY tools/bench/train.py --repeats 3 --devices cuda --json "$WORK/bench_train.json"
# Data for the CLI stages: small, made on the CPU
stage data 120 bash -c "$PY -m vipcdata.cli generate --procedural all:2 --out '$WORK/data' --workers 4 --no-progress &&
  $PY -m vipcdata.cli shard --src '$WORK/data' --out '$WORK/shards' --workers 4 --no-progress"
stage loader 60 $PY tools/gpu/check.py loader --shards "$WORK/shards" --out "$WORK"
# The CLI under torchrun (one process: its environment, the device choice, the step checkpoints;
# NCCL between ranks needs a second GPU), then the evaluation of what it wrote. Without CUDA on
# the CPU, two steps and one category's pairs: the dry run proves the path, not the speed.
if [ -n "$CUDA" ]; then steps=10 every=5 only=(); else steps=2 every=1 only=(--categories airplane); fi
NOTE="on $DEV, $steps steps" stage train_torchrun 120 $PY -m torch.distributed.run --standalone --nproc_per_node 1 \
  -m xmfnet.cli train --shards "$WORK/shards" --out "$WORK/run" --preset paper --batch-size 8 --epochs 1 \
  --max-steps $steps --checkpoint-every $every --device "$DEV" --amp auto --workers 4 --no-progress
NOTE="on $DEV ${only[*]}" stage eval 90 $PY -m torch.distributed.run --standalone --nproc_per_node 1 -m xmfnet.cli eval \
  --checkpoint "$WORK/run/checkpoints/last.pt" --shards "$WORK/shards" --split train --device "$DEV" \
  --out "$WORK/eval" "${only[@]}"
[ -f "$WORK/eval/metrics.md" ] && cp "$WORK/eval/metrics.md" "$WORK/eval.md"  # its table, into the summary
# EGL rendering speed, last: a failure here cannot stop the CUDA checks
stage egl 60 bash -c "$PY tools/bench/generate.py --repeats 3 --markdown > '$WORK/bench_generate.md'"

$PY tools/gpu/check.py summary --work "$WORK" --out "$OUT"
cat "$OUT/summary.md"
