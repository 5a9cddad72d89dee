#!/usr/bin/env bash
# The main job on the bundled procedural shapes, under ten minutes on 2 CPU cores:
# generate a dataset -> shard it -> train XMFnet (small-2048: 512 points in, the protocol's
# 2048 out; L1 Chamfer + 2 x DCD) -> evaluate -> pictures. Sizes, epochs, schedule and loss:
# docs/RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-demo}
EPOCHS=${EPOCHS:-12}
MILESTONES=${MILESTONES:-10}
export PATH="$PWD/.venv/bin:$PATH"
# Idle OpenMP threads spin briefly, then sleep. Spinning long (the default) made training 7x
# slower next to one busy process; sleeping at once (OMP_WAIT_POLICY=PASSIVE) costs 1.35x on a
# quiet machine; 10,000 spins cost 1.1x quiet and 2x next to a busy process (docs/RESULTS.md).
export GOMP_SPINCOUNT=${GOMP_SPINCOUNT:-10000}
TIMES=()
step() {  # run a stage and keep its wall time for the summary
  local name=$1 t0=$SECONDS
  shift
  "$@"
  TIMES+=("$name $((SECONDS - t0)) s")
}
step generate vipc generate --procedural all:8 --out "$OUT/data" --workers 2 --preview 8
step shard vipc shard --src "$OUT/data" --out "$OUT/shards" --workers 2
step inspect vipc inspect "$OUT/shards/train.json" --sheet "$OUT/shards/samples.png"
step train xmfnet train --shards "$OUT/shards" --val-shards "$OUT/shards" --out "$OUT/run" --preset small-2048 \
  --epochs "$EPOCHS" --batch-size 16 --milestones "$MILESTONES" --dcd-weight 2 --workers 2
step eval xmfnet eval --checkpoint "$OUT/run/checkpoints/last.pt" --shards "$OUT/shards" --out "$OUT/eval"
# The bundled pretrained models (xmfnet/pretrained, tools/pretrain/pretrain.py) on the same test pairs.
BUNDLED=$(python -c "from xmfnet import pretrained; print(' '.join(pretrained.names()))")
ROWS=("demo model (small-2048, trained above)=$OUT/eval")
for name in $BUNDLED; do
  step "eval $name" xmfnet eval --checkpoint "$name" --shards "$OUT/shards" --out "$OUT/eval-$name"
  ROWS+=("$name (bundled)=$OUT/eval-$name")
done
step table python tools/demo/table.py "${ROWS[@]}" --out "$OUT/table.md"
step figures python tools/demo/figures.py --checkpoint "$OUT/run/checkpoints/last.pt" \
  $(for name in $BUNDLED; do echo --checkpoint "$name"; done) --shards "$OUT/shards" --out "$OUT/completions.png"
echo "wall time: $(IFS=,; echo "${TIMES[*]}" | sed 's/,/, /g'); total $SECONDS s"
cat <<MSG

Done. Look at:
  $OUT/data/preview.png        renders, silhouettes, depth, partial and complete clouds
  $OUT/shards/samples.png      shard samples
  $OUT/run/curves.png          training curves        ($OUT/run/metrics.jsonl)
  $OUT/eval/metrics.md         CD x1e3 / F-score@0.001 per category and view
  $OUT/table.md                the partial, the demo's model and the bundled models side by side
  $OUT/completions.png         image, partial, completion, ground truth
MSG
