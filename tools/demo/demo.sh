#!/usr/bin/env bash
# The main job, under ten minutes on 2 CPU cores: on the bundled procedural shapes, generate a
# dataset -> shard it -> train XMFnet (small-2048: 512 points in, the protocol's 2048 out; L1
# Chamfer + 2 x DCD) -> evaluate it and the bundled models -> pictures; then the bundled models
# trained on real meshes, on the open corpus's test split (real meshes nobody trained on; its
# Debian package is fetched with apt-get download). Sizes, epochs, schedule and loss:
# docs/RESULTS.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${OUT:-demo}
EPOCHS=${EPOCHS:-3}
MILESTONES=${MILESTONES:-2}
VAL_EVERY=${VAL_EVERY:-2}
# The first OPEN_VIEWS of each test object's 24 views (all 83 objects): a subset of the pairs
# of the bundled open models' cards (docs/CORPUS.md), which score all 24. Epochs and views are
# what keeps the demo within 10 minutes on a 2-core VM without AVX-512 (docs/RESULTS.md).
OPEN_VIEWS=${OPEN_VIEWS:-1}
export PATH="$PWD/.venv/bin:$PATH"
# Idle OpenMP threads spin briefly, then sleep. Spinning long (the default) made training 7x
# slower next to one busy process; sleeping at once (OMP_WAIT_POLICY=PASSIVE) costs 1.35x on a
# quiet machine; 10,000 spins cost 1.1x quiet and 2x next to a busy process (docs/RESULTS.md).
export GOMP_SPINCOUNT=${GOMP_SPINCOUNT:-10000}
TIMES=()
step() {  # run a stage and keep its wall time for the summary
  local name=$1 t0=$SECONDS
  shift
  "$@" || return
  TIMES+=("$name $((SECONDS - t0)) s")
}
step generate vipc generate --procedural all:8 --out "$OUT/data" --workers 2 --preview 8
step shard vipc shard --src "$OUT/data" --out "$OUT/shards" --workers 2
step inspect vipc inspect "$OUT/shards/train.json" --sheet "$OUT/shards/samples.png"
step train xmfnet train --shards "$OUT/shards" --val-shards "$OUT/shards" --out "$OUT/run" --preset small-2048 \
  --epochs "$EPOCHS" --batch-size 16 --milestones "$MILESTONES" --dcd-weight 2 --workers 2 \
  --val-every "$VAL_EVERY"
step eval xmfnet eval --checkpoint "$OUT/run/checkpoints/last.pt" --shards "$OUT/shards" --out "$OUT/eval"
# The bundled pretrained models (xmfnet/pretrained, tools/pretrain/pretrain.py), each on the
# test split of the data it was trained on: the procedural ones on the demo's test pairs.
bundled() { python -c "from xmfnet import pretrained as p; print(' '.join(n for n in p.names() if p.trained_on(n) == '$1'))"; }
PROCEDURAL=$(bundled procedural)
OPEN=$(bundled open)
ROWS=("demo model (small-2048, trained above)=$OUT/eval")
for name in $PROCEDURAL; do
  step "eval $name" xmfnet eval --checkpoint "$name" --shards "$OUT/shards" --out "$OUT/eval-$name"
  ROWS+=("$name (bundled)=$OUT/eval-$name")
done
step table python tools/demo/table.py "${ROWS[@]}" --split "the demo's test split" --out "$OUT/table.md"
step figures python tools/demo/figures.py --checkpoint "$OUT/run/checkpoints/last.pt" \
  $(for name in $PROCEDURAL; do echo --checkpoint "$name"; done) --shards "$OUT/shards" --out "$OUT/completions.png"
open_corpus() {  # the open models on the open corpus's test split (docs/CORPUS.md)
  step corpus vipc corpus --out "$OUT/corpus" --test-only --views "$OPEN_VIEWS" &&
  step "generate open" vipc generate --meshes "$OUT/corpus" --train-fraction 1 --out "$OUT/open-data" --workers 2 &&
  step "shard open" vipc shard --src "$OUT/open-data" --out "$OUT/open-shards" \
    --split-lists "test=$OUT/corpus/splits/test_list.txt" --workers 2 || return
  local rows=() name
  for name in $OPEN; do
    step "eval $name" xmfnet eval --checkpoint "$name" --shards "$OUT/open-shards" --out "$OUT/eval-$name" || return
    rows+=("$name (bundled)=$OUT/eval-$name")
  done
  step "open table" python tools/demo/table.py "${rows[@]}" \
    --split "the open corpus's test split, $OPEN_VIEWS of 24 views per object" --out "$OUT/open_table.md" &&
  step "open figures" python tools/demo/figures.py $(for name in $OPEN; do echo --checkpoint "$name"; done) \
    --shards "$OUT/open-shards" --out "$OUT/open_completions.png"
}
if [ -z "$OPEN" ]; then
  echo "no bundled model trained on the open corpus: its rows are left out"
elif ! open_corpus; then
  echo "the open corpus's rows are left out: a stage above failed (vipc corpus needs apt-get download)"
fi
echo "wall time: $(IFS=,; echo "${TIMES[*]}" | sed 's/,/, /g'); total $SECONDS s"
cat <<MSG

Done. Look at:
  $OUT/data/preview.png        renders, silhouettes, depth, partial and complete clouds
  $OUT/shards/samples.png      shard samples
  $OUT/run/curves.png          training curves        ($OUT/run/metrics.jsonl)
  $OUT/eval/metrics.md         CD x1e3 / F-score@0.001 per category and view
  $OUT/table.md                the partial, the demo's model and the bundled models side by side
  $OUT/completions.png         image, partial, completion, ground truth
  $OUT/open_table.md           the bundled open models on real meshes nobody trained on
  $OUT/open_completions.png    their completions
MSG
