#!/bin/bash
# Held-still feet of a model file on one split's clips: each clip's double-support frame
# held still for 3 s, after fit_body for simulated 1.50 / 1.70 / 1.90 m users
# (runtime/tools/body_measure.py; docs/decisions.md, "Held-still feet on many clips").
# Clips: every dataset-1 sequence of the split, every 10th dataset-2 one (its repeated takes),
# every CMU take of the split. Selection uses val only; test is reported, never chosen on.
#   bench/held_still.sh MODEL.onnx [CACHE] [val|test]     (defaults: cache, val)
set -euo pipefail
model=$1; cache=${2:-cache}; split=${3:-val}
here=$(cd "$(dirname "$0")/.." && pwd)/models/data_split
clips=()
while read -r s; do clips+=("$cache/bandai/dataset-1/$s.npz"); done \
  < <(grep '^dataset-1_' "$here/bandai_${split}_v2.txt")
while read -r s; do clips+=("$cache/bandai/dataset-2/$s.npz"); done \
  < <(grep '^dataset-2_' "$here/bandai_${split}_v2.txt" | awk 'NR % 10 == 1')
while read -r s; do clips+=("$cache/cmu/$s.npz"); done < <(grep -v '^#' "$here/cmu_${split}.txt")
exec python -m bpg.runtime.tools.body_measure floor "${clips[@]}" --hold-still 3 --model "$model"
