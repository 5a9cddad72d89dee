#!/usr/bin/env bash
# The main job on the bundled procedural shapes: generate a dataset and a contact sheet.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-demo}
export PATH="$PWD/.venv/bin:$PATH"
vipc generate --procedural all:5 --out "$OUT/data" --workers 2 --preview 8
echo "dataset: $OUT/data   contact sheet: $OUT/data/preview.png"
