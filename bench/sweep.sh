#!/usr/bin/env bash
# The 100k-sample variant sweep of issue #11 (docs/decisions.md, 2026-12-16): every variant x
# seed is one `bpg train` run, JOBS at a time with one thread each; finished runs are skipped,
# killed ones resumed (--resume).
#
#   bench/sweep.sh [VARIANT ...]      (default: every variant below)
#
# Env: DATA (motion cache, default cache), RUNS (default ~/bpg-runs/sweep), SEEDS (default
# "0 1 2"), SAMPLES (default 100000), TRAIN_SPLIT / VAL_SPLIT (default train_v2 / val_v2),
# JOBS (parallel runs, default 2), EXTRA (more bpg train flags for every run).
set -euo pipefail
{  # the whole script is read before it runs: editing it mid-sweep cannot change a running sweep
export DATA="${DATA:-cache}" RUNS="${RUNS:-$HOME/bpg-runs/sweep}" SAMPLES="${SAMPLES:-100000}"
export TRAIN_SPLIT="${TRAIN_SPLIT:-train_v2}" VAL_SPLIT="${VAL_SPLIT:-val_v2}" EXTRA="${EXTRA:-}"
SEEDS="${SEEDS:-0 1 2}"
JOBS="${JOBS:-2}"

H="--set canonical_heading=true --set standardize=true"
B="$H --set aux_head=false"
D="$B --set joint_head=true --set res_blocks=2"
AUG="yaw,mirror,proportions,mounting,speed"
CMU="--train-split train_v2+cmu_train --val-split val_v2+cmu_val"  # Bandai + CMU (issue #15)
variant() {  # name -> "config flags..."
  case $1 in
    edge) echo "edge" ;;
    edge-hs) echo "edge $H" ;;
    edge-hs-noaux) echo "edge $B" ;;
    edge-hs-noaux-jh2) echo "edge $D" ;;
    edge-hs-noaux-jh2-nl-skip) echo "edge $D --set non_local=true --set frame_skip=true" ;;
    edge-hs-noaux-jh2-c36d96) echo "edge $D --set channels=36 --set node_dim=96" ;;
    edge-h-noaux) echo "edge --set canonical_heading=true --set aux_head=false" ;;
    edge-hs-noaux-nl-skip) echo "edge $B --set non_local=true --set frame_skip=true" ;;
    edge-hs-noaux-c36d96) echo "edge $B --set channels=36 --set node_dim=96" ;;
    edge-hs-noaux-jh2-lowdrop) echo "edge $D --set dropout=0.05 --set sci_dropout=0.0" ;;
    edge-hs-noaux-bal) echo "edge $B --sampler balanced" ;;
    edge-hs-noaux-aug) echo "edge $B --augment $AUG" ;;
    edge-hs-noaux-bal-aug) echo "edge $B --sampler balanced --augment $AUG" ;;
    edge-hs-noaux-bal-cmu) echo "edge $B --sampler balanced $CMU" ;;
    # the candidate's recipe at C = 24: 12 node slots, 11 kept (issue #11 item 4, no wasted
    # slots), 0.58 M parameters; the current-frame level's weights 0.56x (issue #12: weight
    # traffic beyond L2 is a large part of the frame)
    edge-hs-noaux-bal-cmu-c24) echo "edge $B --set channels=24 --sampler balanced $CMU" ;;
    # the peak learning rate of the shared recipe (1e-3) halved and doubled (issue #11 item 4)
    edge-hs-noaux-bal-cmu-c24-lr5e-4)
      echo "edge $B --set channels=24 --sampler balanced $CMU --lr 5e-4" ;;
    edge-hs-noaux-bal-cmu-c24-lr2e-3)
      echo "edge $B --set channels=24 --sampler balanced $CMU --lr 2e-3" ;;
    # ... with the hold augmentation (the body stops mid-motion: docs/training.md)
    edge-hs-noaux-bal-cmu-c24-hold)
      echo "edge $B --set channels=24 --sampler balanced --augment yaw,hold $CMU" ;;
    # ... with the still augmentation (a user standing still in any pose: docs/training.md)
    edge-hs-noaux-bal-cmu-c24-still)
      echo "edge $B --set channels=24 --sampler balanced --augment yaw,still $CMU" ;;
    # the position loss in the head frame (the joint the metrics pin), weighted up, both
    edge-hs-noaux-bal-cmu-c24-posh)
      echo "edge $B --set channels=24 --sampler balanced $CMU --pos-frame head" ;;
    # ... and with the still augmentation (eighth session: the head frame alone sank the feet
    # of held-still users at 4 M)
    edge-hs-noaux-bal-cmu-c24-posh-still)
      echo "edge $B --set channels=24 --sampler balanced --augment yaw,still $CMU --pos-frame head" ;;
    # one graph layer (no residual block): 33 fewer graph nodes, ~16 % less time a frame
    # (ninth session), the room a hand-reach stage needs under the latency gate
    edge-hs-noaux-bal-cmu-c24-rb0)
      echo "edge $B --set channels=24 --set res_blocks=0 --sampler balanced $CMU" ;;
    # ... with the still augmentation (its 4 M run's held-still feet failed the shipping rule)
    edge-hs-noaux-bal-cmu-c24-rb0-still)
      echo "edge $B --set channels=24 --set res_blocks=0 --sampler balanced --augment yaw,still $CMU" ;;
    # the edge MLPs at half width (hidden 64): -8 % a frame in the ninth session's structure
    # latency run, the one width that moved the time (tenth session)
    edge-hs-noaux-bal-cmu-c24-eh64)
      echo "edge $B --set channels=24 --set edge_hidden=64 --sampler balanced $CMU" ;;
    edge-hs-noaux-bal-cmu-c24-pw3)
      echo "edge $B --set channels=24 --sampler balanced $CMU --pos-weight 3" ;;
    edge-hs-noaux-bal-cmu-c24-posh-pw3|edge-hs-noaux-bal-cmu-c24-posh-pw10)
      echo "edge $B --set channels=24 --sampler balanced $CMU --pos-frame head --pos-weight ${1##*-pw}" ;;
    edge-hs-noaux-bal-aug-cmu) echo "edge $B --sampler balanced --augment $AUG $CMU" ;;
    # one augmentation at a time on the 1 M candidate's recipe (issue #11 item 3: each measured)
    edge-hs-noaux-bal-cmu-aug-mirror|edge-hs-noaux-bal-cmu-aug-proportions|\
    edge-hs-noaux-bal-cmu-aug-mounting|edge-hs-noaux-bal-cmu-aug-speed)
      echo "edge $B --sampler balanced --augment yaw,${1##*-aug-} $CMU" ;;
    # ablations of issue #11 item 7 on the new base (edge-hs-noaux-bal)
    edge-bal-no_feature_integration|edge-bal-no_spatial|edge-bal-vanilla_gcn|edge-bal-no_pyramid|\
    edge-bal-no_temporal) echo "edge $B --sampler balanced --set ${1#edge-bal-}=true" ;;
    avatarposer) echo "avatarposer --amp bf16" ;;
    avatarposer-hs) echo "avatarposer $H --amp bf16" ;;
    avatarposer-hs-bal) echo "avatarposer $H --amp bf16 --sampler balanced" ;;
    avatarposer-hs-bal-cmu) echo "avatarposer $H --amp bf16 --sampler balanced $CMU" ;;
    avatarposer-hs-bal-cmu-lr2e-3)
      echo "avatarposer $H --amp bf16 --sampler balanced $CMU --lr 2e-3" ;;
    avatarposer-hs-bal-cmu-posh)
      echo "avatarposer $H --amp bf16 --sampler balanced $CMU --pos-frame head" ;;
    avatarposer-hs-bal-cmu-posh-pw3)
      echo "avatarposer $H --amp bf16 --sampler balanced $CMU --pos-frame head --pos-weight 3" ;;
    *) return 1 ;;
  esac
}
ALL=(edge edge-hs edge-hs-noaux edge-h-noaux edge-hs-noaux-jh2 edge-hs-noaux-jh2-nl-skip
     edge-hs-noaux-jh2-c36d96 edge-hs-noaux-jh2-lowdrop edge-hs-noaux-nl-skip
     edge-hs-noaux-c36d96 edge-hs-noaux-bal edge-hs-noaux-aug
     edge-hs-noaux-bal-aug edge-hs-noaux-bal-cmu edge-hs-noaux-bal-aug-cmu avatarposer
     avatarposer-hs avatarposer-hs-bal avatarposer-hs-bal-cmu edge-bal-no_feature_integration
     edge-bal-no_spatial edge-bal-vanilla_gcn edge-bal-no_pyramid edge-bal-no_temporal
     edge-hs-noaux-bal-cmu-aug-mirror edge-hs-noaux-bal-cmu-aug-proportions
     edge-hs-noaux-bal-cmu-aug-mounting edge-hs-noaux-bal-cmu-aug-speed
     edge-hs-noaux-bal-cmu-c24 edge-hs-noaux-bal-cmu-c24-hold
     edge-hs-noaux-bal-cmu-c24-still edge-hs-noaux-bal-cmu-c24-lr5e-4
     edge-hs-noaux-bal-cmu-c24-lr2e-3 avatarposer-hs-bal-cmu-lr2e-3
     edge-hs-noaux-bal-cmu-c24-posh edge-hs-noaux-bal-cmu-c24-posh-still edge-hs-noaux-bal-cmu-c24-pw3
     edge-hs-noaux-bal-cmu-c24-posh-pw3 edge-hs-noaux-bal-cmu-c24-posh-pw10
     avatarposer-hs-bal-cmu-posh avatarposer-hs-bal-cmu-posh-pw3)
[ $# -gt 0 ] && ALL=("$@")

run_one() {  # out config flags...
  local out=$1 cfg=$2; shift 2
  [ -f "$out/summary.json" ] && return 0
  mkdir -p "$out"
  local mode=(--samples "$SAMPLES"); [ -f "$out/last.pt" ] && mode=(--resume)
  local splits=(--train-split "$TRAIN_SPLIT" --val-split "$VAL_SPLIT")
  [[ " $* " == *" --train-split "* ]] && splits=()  # the variant names its own
  # shellcheck disable=SC2086
  bpg train --config "$cfg" "$@" --data "$DATA" --out "$out" "${mode[@]}" \
    --threads 1 --no-progress --val-every 100 --val-samples 2048 --ckpt-every 100 \
    "${splits[@]}" $EXTRA >>"$out/train.log" 2>&1 \
    && echo "done $out" || echo "FAILED $out (see $out/train.log)"
}
export -f run_one
for name in "${ALL[@]}"; do
  spec=$(variant "$name") || { echo "unknown variant $name" >&2; exit 2; }
  for s in $SEEDS; do echo "$RUNS/$name-s$s $spec --seed $s"; done
done | xargs -r -P "$JOBS" -L 1 bash -c 'run_one "$@"' _
exit
}
