#!/usr/bin/env bash
# Reproduce every figure of bench/results/ and the shipped model, from the shared data.
#
#   bench/reproduce.sh [all|data|train|eval|sweep|m1|ship|bench]   (default: all)
#
# Run from the repository root in a venv with `pip install -e '.[train,render,dev]'`.
# Stages are idempotent where the tools are (data prepare skips done files, train --resume
# continues a killed run). On the project's 2-core CPU machine: data ~1-3 min, training
# ~2 h for the 2026-12-14 runs (two at a time, one thread each) plus ~2.3 h for the 2026-12-16
# block (one at a time, two threads), eval ~15 min, bench ~30 min.
set -euo pipefail
STAGE="${1:-all}"
ROOT="${BPG_DATA_ROOT:-../shared/data/bandai-namco-motion}"
B="bpg"
T="--threads 1 --no-progress"
V="--val-every 100 --val-samples 2048 --ckpt-every 100"
# The 2026-12-14/16 runs below used the version-1 split and selection rule; `bpg train`'s
# defaults moved to version 2 on 2026-12-16 (docs/training.md), so they are named here.
V1="--train-split train --val-split val --val-select frames"

train() {  # name out samples [extra...]: start, or resume a killed run
  local cfg=$1 out=$2 n=$3; shift 3
  if [ -f "$out/summary.json" ]; then return; fi
  if [ -f "$out/last.pt" ]; then $B train --config "$cfg" --out "$out" --resume $T "$@";
  else $B train --config "$cfg" --out "$out" --samples "$n" $T $V1 "$@"; fi
}

val_tables() {  # RUNS STEM TITLE CAND OTHERS MODE...: validation tables of CAND beside the
  # shipped structure and the comma-listed OTHERS ("" for none), CAND compared with each
  local runs=$1 stem=$2 title=$3 cand=$4 others=$5 reach o; shift 5
  local cmp=(--compare "$cand=edge-hs-noaux-bal-cmu-c24")
  for o in ${others//,/ }; do cmp+=(--compare "$cand=$o"); done
  for reach in "$@"; do
    $B bench sweep-report "$runs" --data cache --split val_v2+cmu_val \
      --variants "edge-hs-noaux-bal-cmu-c24${others:+,$others},$cand" --hand-reach "$reach" \
      "${cmp[@]}" --out "bench/results/${stem}_$reach" --title "$title, hand reach $reach"
  done
}

feet() {  # RUN...: held-still feet of each run's best checkpoint (validation clips)
  local r
  for r in "$@"; do
    $B export "$r/best.pt" --out /tmp/feet.onnx
    $B bench held-still /tmp/feet.onnx --cache cache
  done
}

if [[ $STAGE == all || $STAGE == data ]]; then
  $B data prepare --source bandai --root "$ROOT" --out cache
  $B data check-retarget --root "$ROOT" --summary-only
  # CMU (a second studio, issue #15): cache/cmu/ beside cache/bandai/
  $B data prepare --source bvh --root ../shared/data/cmu-acrnn --out cache
fi

if [[ $STAGE == all || $STAGE == train ]]; then
  train trivial runs/trivial 0
  # the shipped model: BPG-edge, 1M samples
  train edge runs/edge-1m 1000000 --val-every 500 --ckpt-every 250 &
  # the equal-budget comparison (100k samples each) and the five ablations at that budget
  train avatarposer runs/avatarposer-100k 100000 --val-every 100 --val-samples 2048 --ckpt-every 50
  for c in edge edge-no_bone_loss edge-no_spatial edge-no_temporal \
           edge-no_feature_integration edge-vanilla_gcn; do
    train $c runs/$c-100k 100000 $V
  done
  wait
  # BPG-paper (175 M parameters) at the budget a CPU allows
  train paper runs/paper-2560 2560 --val-every 10 --val-samples 256 --ckpt-every 2
  # the 1M equal-budget comparison (2026-12-16): AvatarPoser under bf16 autocast (faster on
  # AMX CPUs, bench/train_throughput.py), its 100k control run in bf16 beside the fp32 one,
  # and edge-large (2.78 M parameters) at 100k and 1M
  T="--threads 2 --no-progress"
  train avatarposer runs/avatarposer-1m 1000000 --amp bf16 --val-every 500 --ckpt-every 250
  train avatarposer runs/avatarposer-100k-bf16 100000 --amp bf16 --val-every 100 \
    --val-samples 2048 --ckpt-every 50
  train edge-large runs/edge-large-100k 100000 $V
  train edge-large runs/edge-large-1m 1000000 --val-every 500 --ckpt-every 250
  T="--threads 1 --no-progress"
fi

if [[ $STAGE == all || $STAGE == eval ]]; then
  for r in trivial edge-1m avatarposer-100k edge-100k edge-no_bone_loss-100k \
           edge-no_spatial-100k edge-no_temporal-100k edge-no_feature_integration-100k \
           edge-vanilla_gcn-100k; do
    $B eval runs/$r/best.pt --split test $T --out runs/$r/eval-test
  done
  for r in avatarposer-1m avatarposer-100k-bf16 edge-large-100k edge-large-1m; do
    $B eval runs/$r/best.pt --split test --threads 2 --no-progress --out runs/$r/eval-test
  done
  # BPG-paper costs ~30 ms per window in batched torch: evaluated on every 10th test sequence
  # (26 sequences, 3417 frames), with the shipped model on the same subset beside it
  S10=models/data_split/bandai_test_every10th.txt
  $B eval runs/paper-2560/best.pt --split $S10 $T --batch 64 --out runs/paper-2560/eval-test10
  $B eval runs/edge-1m/best.pt --split $S10 $T --out runs/edge-1m/eval-test10
  $B bench accuracy \
    "trivial (mean pose)=runs/trivial/eval-test/metrics.json" \
    "AvatarPoser 100k=runs/avatarposer-100k/eval-test/metrics.json" \
    "AvatarPoser 100k (bf16 autocast)=runs/avatarposer-100k-bf16/eval-test/metrics.json" \
    "AvatarPoser 1M (bf16 autocast)=runs/avatarposer-1m/eval-test/metrics.json" \
    "BPG-edge 100k=runs/edge-100k/eval-test/metrics.json" \
    "BPG-edge-large 100k=runs/edge-large-100k/eval-test/metrics.json" \
    "BPG-edge 1M (shipped)=runs/edge-1m/eval-test/metrics.json" \
    "BPG-edge-large 1M=runs/edge-large-1m/eval-test/metrics.json" \
    "BPG-paper 2.56k (test subset)=runs/paper-2560/eval-test10/metrics.json" \
    "BPG-edge 1M (test subset)=runs/edge-1m/eval-test10/metrics.json" \
    "no bone loss 100k=runs/edge-no_bone_loss-100k/eval-test/metrics.json" \
    "no spatial 100k=runs/edge-no_spatial-100k/eval-test/metrics.json" \
    "no temporal 100k=runs/edge-no_temporal-100k/eval-test/metrics.json" \
    "no feature integration 100k=runs/edge-no_feature_integration-100k/eval-test/metrics.json" \
    "vanilla GCN 100k=runs/edge-vanilla_gcn-100k/eval-test/metrics.json" \
    --compare "BPG-edge 1M (shipped)" "AvatarPoser 1M (bf16 autocast)" \
    --compare "BPG-edge-large 1M" "AvatarPoser 1M (bf16 autocast)" \
    --compare "BPG-edge 100k" "AvatarPoser 100k" \
    --compare "BPG-edge-large 100k" "AvatarPoser 100k" --ablation-base "BPG-edge 100k" \
    --out bench/results/v1
fi

if [[ $STAGE == all || $STAGE == sweep ]]; then
  # 2026-12-16 (issue #11): the new recipe. 100k-sample variants x seeds 0-2 on the v2 split
  # (unseen contents held out; best.pt on the mean of the dataset-1/dataset-2 validation MPJPE),
  # one thread per run, run directories under ~/bpg-runs (outside the work tree, resumable).
  DATA=cache bench/sweep.sh edge edge-hs-noaux edge-hs-noaux-jh2 avatarposer-hs \
    edge-hs-noaux-bal edge-hs-noaux-aug edge-hs-noaux-bal-cmu edge-hs-noaux-nl-skip \
    edge-hs-noaux-c36d96
  # selection: validation only
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split val_v2 \
    --out bench/results/sweep_100k
  # the chosen comparisons on the test split, the unseen contents and CMU's test takes
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split test_v2+cmu_test \
    --unseen-split unseen_content --out bench/results/accuracy_100k_seeds \
    --variants edge,edge-hs-noaux,avatarposer-hs,edge-hs-noaux-bal,edge-hs-noaux-aug,edge-hs-noaux-bal-cmu \
    --compare edge-hs-noaux=avatarposer-hs --compare edge=avatarposer-hs \
    --title "Test split by domain, 100k samples, mean ± std over 3 seeds"
  # the new recipe at 1M samples (the shipped model since 2026-12-16)
  R=~/bpg-runs/edge-hs-noaux-1m-s0
  F="--set canonical_heading=true --set standardize=true --set aux_head=false"
  if [ ! -f $R/summary.json ]; then
    $B train --config edge $F --data cache --out $R --samples 1000000 --seed 0 $T \
      --val-every 500 --ckpt-every 250 --val-samples 2048 $( [ -f $R/last.pt ] && echo --resume )
  fi
  $B eval $R/best.pt --split test_v2+cmu_test --data cache $T --out $R/eval-test
  $B eval runtime/assets/bpg_edge.onnx --split test_v2+cmu_test --data cache $T \
    --out runs/shipped-eval-v2
  # bench/results/accuracy.md/json: every report by domain (per seed, and the 1M rows)
  E=eval-test_v2+cmu_test/metrics.json; S=~/bpg-runs/sweep; rows=()
  for v in edge edge-hs-noaux avatarposer-hs edge-hs-noaux-bal-cmu; do
    for s in 0 1 2; do rows+=("$v 100k s$s=$S/$v-s$s/$E"); done
  done
  $B bench accuracy "shipped BPG-edge 1M (2026-12-14)=runs/shipped-eval-v2/metrics.json" \
    "BPG-edge new recipe 1M s0=$R/eval-test/metrics.json" "${rows[@]}" \
    --compare "edge-hs-noaux 100k s0" "avatarposer-hs 100k s0" \
    --compare "edge-hs-noaux 100k s1" "avatarposer-hs 100k s1" \
    --compare "edge-hs-noaux 100k s2" "avatarposer-hs 100k s2" --out bench/results
fi

if [[ $STAGE == all || $STAGE == m1 ]]; then
  # 2026-12-16, second session (issue #11 items 4, 6, 7): the two best 100k variants on
  # validation (edge-hs-noaux-bal, edge-hs-noaux-bal-cmu) at 1M samples, seeds 0 and 1, one run
  # at a time; the ablations of the new base at 100k, 3 seeds; AvatarPoser on the chosen recipe
  # at 1M (resumable: ~2-3 h of one core).
  for s in 0 1; do
    DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=$s JOBS=1 \
      bench/sweep.sh edge-hs-noaux-bal-cmu edge-hs-noaux-bal
  done
  DATA=cache JOBS=1 bench/sweep.sh edge-bal-no_feature_integration edge-bal-no_spatial \
    edge-bal-vanilla_gcn edge-bal-no_pyramid edge-bal-no_temporal
  DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=0 JOBS=1 bench/sweep.sh avatarposer-hs-bal-cmu
  DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=1 JOBS=1 bench/sweep.sh avatarposer-hs-bal-cmu
  # the candidate trained longer (issue #11 item 6: >= 4M samples; ~2 h of one core, resumable)
  DATA=cache RUNS=~/bpg-runs/m4 SAMPLES=4000000 SEEDS=0 JOBS=1 bench/sweep.sh edge-hs-noaux-bal-cmu
  # the peak learning rate 2e-3 confirmed at 1M samples, 2 seeds (sixth session)
  for s in 0 1; do
    DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=$s JOBS=1 \
      bench/sweep.sh edge-hs-noaux-bal-cmu-c24-lr2e-3
  done
  $B bench sweep-report ~/bpg-runs/m1 --data cache --split val_v2+cmu_val \
    --variants edge-hs-noaux-bal-cmu-c24,edge-hs-noaux-bal-cmu-c24-lr2e-3 --out bench/results/lr_1m \
    --title "Peak learning rate 2e-3 against the recipe's 1e-3, C = 24, validation by domain, 1M samples (selection only)" \
    --compare edge-hs-noaux-bal-cmu-c24-lr2e-3=edge-hs-noaux-bal-cmu-c24
  # the C = 24 recipe with the still augmentation at 2M samples (sixth session, one seed)
  DATA=cache RUNS=~/bpg-runs/m2 SAMPLES=2000000 SEEDS=0 JOBS=1 \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24-still
  $B bench sweep-report ~/bpg-runs/m2 --data cache --split val_v2+cmu_val \
    --out bench/results/sweep_2m \
    --title "Validation by domain, 2M samples: the C = 24 recipe with the still augmentation (selection only)"
  $B bench sweep-report ~/bpg-runs/m2 --data cache --split test_v2+cmu_test \
    --unseen-split unseen_content --out bench/results/accuracy_2m \
    --title "Test split by domain, 2M samples: the C = 24 recipe with the still augmentation"
  # ... and the C = 24 structure (seed 0: the shipped model since 2026-12-17)
  DATA=cache RUNS=~/bpg-runs/m4 SAMPLES=4000000 SEEDS="0 1" JOBS=1 \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24
  $B bench sweep-report ~/bpg-runs/m4 --data cache --split val_v2+cmu_val \
    --out bench/results/sweep_4m --title "Validation by domain, 4M samples (selection only)" \
    --compare edge-hs-noaux-bal-cmu-c24=edge-hs-noaux-bal-cmu
  $B bench sweep-report ~/bpg-runs/m4 --data cache --split test_v2+cmu_test \
    --unseen-split unseen_content --out bench/results/accuracy_4m \
    --title "Test split by domain, the candidate at 4M samples"
  # the candidate's recipe at C = 24 (fourth session; shipped: seed 1) and with the hold
  # augmentation (seed 0)
  for s in 0 1; do
    DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=$s JOBS=1 \
      bench/sweep.sh edge-hs-noaux-bal-cmu-c24
  done
  DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=0 JOBS=1 \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24-hold
  V=edge-hs-noaux-bal-cmu,edge-hs-noaux-bal-cmu-c24,edge-hs-noaux-bal-cmu-c24-hold
  V=$V,edge-hs-noaux-bal,avatarposer-hs-bal-cmu
  $B bench sweep-report ~/bpg-runs/m1 --data cache --split val_v2+cmu_val --variants $V \
    --out bench/results/sweep_1m --title "Validation by domain, 1M samples (selection only)" \
    --compare edge-hs-noaux-bal-cmu=avatarposer-hs-bal-cmu \
    --compare edge-hs-noaux-bal-cmu-c24=avatarposer-hs-bal-cmu \
    --compare edge-hs-noaux-bal-cmu-c24=edge-hs-noaux-bal-cmu \
    --compare edge-hs-noaux-bal-cmu-c24-hold=edge-hs-noaux-bal-cmu-c24
  $B bench sweep-report ~/bpg-runs/m1 --data cache --split test_v2+cmu_test --variants $V \
    --unseen-split unseen_content --out bench/results/accuracy_1m_seeds \
    --title "Test split by domain, 1M samples" \
    --compare edge-hs-noaux-bal-cmu=avatarposer-hs-bal-cmu \
    --compare edge-hs-noaux-bal-cmu-c24=avatarposer-hs-bal-cmu
  # one augmentation at a time on the candidate's recipe (issue #11 item 3), 100k, 3 seeds
  DATA=cache JOBS=1 bench/sweep.sh edge-hs-noaux-bal-cmu-aug-mirror \
    edge-hs-noaux-bal-cmu-aug-proportions edge-hs-noaux-bal-cmu-aug-mounting \
    edge-hs-noaux-bal-cmu-aug-speed
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split val_v2+cmu_val \
    --variants edge-hs-noaux-bal-cmu,edge-hs-noaux-bal-cmu-aug-mirror,edge-hs-noaux-bal-cmu-aug-proportions,edge-hs-noaux-bal-cmu-aug-mounting,edge-hs-noaux-bal-cmu-aug-speed \
    --out bench/results/augment_100k \
    --title "One augmentation at a time on the 1M candidate recipe, validation by domain, 100k samples (selection only)"
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split test_v2+cmu_test \
    --unseen-split unseen_content --variants edge-hs-noaux-bal-cmu,edge-hs-noaux-bal-cmu-aug-mirror,edge-hs-noaux-bal-cmu-aug-proportions,edge-hs-noaux-bal-cmu-aug-mounting,edge-hs-noaux-bal-cmu-aug-speed \
    --out bench/results/augment_100k_test \
    --title "One augmentation at a time on the 1M candidate recipe, test split by domain, 100k samples"
  # the peak learning rate of the C = 24 recipe (issue #11 item 4; sixth session), 100k, 3 seeds
  DATA=cache JOBS=1 bench/sweep.sh edge-hs-noaux-bal-cmu-c24 edge-hs-noaux-bal-cmu-c24-lr5e-4 \
    edge-hs-noaux-bal-cmu-c24-lr2e-3
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split val_v2+cmu_val \
    --variants edge-hs-noaux-bal-cmu-c24,edge-hs-noaux-bal-cmu-c24-lr5e-4,edge-hs-noaux-bal-cmu-c24-lr2e-3 \
    --out bench/results/lr_100k \
    --title "Peak learning rate of the C = 24 recipe, validation by domain, 100k samples (selection only)" \
    --compare edge-hs-noaux-bal-cmu-c24-lr2e-3=edge-hs-noaux-bal-cmu-c24 \
    --compare edge-hs-noaux-bal-cmu-c24-lr5e-4=edge-hs-noaux-bal-cmu-c24
  # one graph layer (res_blocks=0, ninth session): 100k, 3 seeds, then 1M, 2 seeds; scored
  # with the network's arms and with the two-bone reach
  DATA=cache JOBS=1 bench/sweep.sh edge-hs-noaux-bal-cmu-c24-rb0
  for s in 0 1; do
    DATA=cache RUNS=~/bpg-runs/m1 SAMPLES=1000000 SEEDS=$s JOBS=1 \
      bench/sweep.sh edge-hs-noaux-bal-cmu-c24-rb0
  done
  V=avatarposer-hs-bal-cmu,edge-hs-noaux-bal-cmu-c24,edge-hs-noaux-bal-cmu-c24-rb0
  for reach in none two_bone_arms swing_arms; do
    $B bench sweep-report ~/bpg-runs/m1 --data cache --split val_v2+cmu_val --variants $V \
      --hand-reach $reach --compare edge-hs-noaux-bal-cmu-c24-rb0=edge-hs-noaux-bal-cmu-c24 \
      --compare edge-hs-noaux-bal-cmu-c24-rb0=avatarposer-hs-bal-cmu \
      --out bench/results/rb0_1m_val_$reach \
      --title "One graph layer (res_blocks=0) at 1M samples, 2 seeds, validation by domain (selection only), hand reach $reach"
  done
  val_tables ~/bpg-runs/sweep rb0_100k_val "One graph layer (res_blocks=0) against the shipped structure, 100k samples, 3 seeds, validation by domain (selection only)" edge-hs-noaux-bal-cmu-c24-rb0 "" none two_bone_arms
  $B bench sweep-report ~/bpg-runs/sweep --data cache --split test_v2+cmu_test \
    --unseen-split unseen_content --out bench/results/ablations_100k \
    --variants edge-hs-noaux-bal,edge-bal-no_feature_integration,edge-bal-no_spatial,edge-bal-vanilla_gcn,edge-bal-no_pyramid,edge-bal-no_temporal \
    --title "Ablations of the new base (edge-hs-noaux-bal), test split by domain, 100k samples"
fi

if [[ $STAGE == all || $STAGE == m1 ]]; then
  # the hand reach (eighth session, docs/model.md "Hand reach"): the 1M runs above and the 4M
  # C = 24 runs scored without and with it (network, two-bone, swing): validation at 1M, test
  # at 4M
  V=avatarposer-hs-bal-cmu,edge-hs-noaux-bal-cmu-c24,edge-hs-noaux-bal-cmu
  for reach in none two_bone_arms swing_arms; do
    $B bench sweep-report ~/bpg-runs/m1 --data cache --split val_v2+cmu_val --variants $V \
      --hand-reach $reach --compare edge-hs-noaux-bal-cmu-c24=avatarposer-hs-bal-cmu \
      --out bench/results/reach_1m_val_$reach \
      --title "The hand reach ($reach) at 1M samples, 2 seeds, validation by domain (selection only)"
  done
  # the one-graph-layer structure at 4M (ninth session, one seed; docs/decisions.md), 2 threads
  DATA=cache RUNS=~/bpg-runs/m4 SAMPLES=4000000 SEEDS=0 JOBS=1 EXTRA="--threads 2" \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24-rb0
  val_tables ~/bpg-runs/m4 rb0_4m_val "One graph layer (res_blocks=0) at 4M samples (seed 0) against the shipped structure (seeds 0, 1; seed 0 shipped), validation by domain (selection only)" edge-hs-noaux-bal-cmu-c24-rb0 "" none two_bone_arms swing_arms
  # held-still feet of the one-layer runs (the reach moves the arms only): 4 M, then the 1 M seeds
  feet ~/bpg-runs/m4/edge-hs-noaux-bal-cmu-c24-rb0-s0 ~/bpg-runs/m1/edge-hs-noaux-bal-cmu-c24-rb0-s{0,1}
  # ... with the still augmentation (tenth session; 2 threads), beside both, and its feet
  DATA=cache RUNS=~/bpg-runs/m4 SAMPLES=4000000 SEEDS=0 JOBS=1 EXTRA="--threads 2" \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24-rb0-still
  val_tables ~/bpg-runs/m4 rb0still_4m_val "One graph layer with the still augmentation at 4M samples (seed 0) against the shipped structure (seeds 0, 1; seed 0 shipped) and the plain one-layer run, validation by domain (selection only)" edge-hs-noaux-bal-cmu-c24-rb0-still edge-hs-noaux-bal-cmu-c24-rb0 none two_bone_arms swing_arms
  feet ~/bpg-runs/m4/edge-hs-noaux-bal-cmu-c24-rb0-still-s0
  # the shipped structure with half-width edge MLPs at 4 M (tenth session), and its feet
  DATA=cache RUNS=~/bpg-runs/m4 SAMPLES=4000000 SEEDS=0 JOBS=1 EXTRA="--threads 2" \
    bench/sweep.sh edge-hs-noaux-bal-cmu-c24-eh64
  val_tables ~/bpg-runs/m4 eh64_4m_val "The edge MLPs at half width (edge_hidden 64) at 4M samples (seed 0) against the shipped structure (seeds 0, 1; seed 0 shipped), validation by domain (selection only)" edge-hs-noaux-bal-cmu-c24-eh64 "" none two_bone_arms
  feet ~/bpg-runs/m4/edge-hs-noaux-bal-cmu-c24-eh64-s0
  for reach in none two_bone_arms; do
    $B bench sweep-report ~/bpg-runs/m4 --data cache --split test_v2+cmu_test \
      --unseen-split unseen_content --variants edge-hs-noaux-bal-cmu-c24 --hand-reach $reach \
      --out bench/results/reach_4m_test_$reach \
      --title "The hand reach ($reach) on the 4M C = 24 runs (seed 0 is the shipped model), test split by domain"
  done
fi

if [[ $STAGE == all || $STAGE == ship ]]; then
  # since 2026-12-17 (sixth session): the 4 M C = 24 Bandai + CMU run of stage m1, seed 0
  # (docs/decisions.md: best validation among the models meeting the latency gate and the
  # held-still condition)
  R=~/bpg-runs/m4/edge-hs-noaux-bal-cmu-c24-s0
  $B export $R/best.pt --out runtime/assets/bpg_edge.onnx \
    --metrics $R/eval-test_v2+cmu_test/metrics.json
  python -m bpg.export.make_golden --cache cache
  python -m bpg.export.parity runtime/assets/bpg_edge.onnx $R/best.pt --cache cache --n 1000
  BPG_EDGE_CHECKPOINT=$R/best.pt BPG_CACHE=cache python -m pytest -q -m slow -k shipped
  # held-still feet on the validation clips (the shipping condition) and the test clips
  $B bench held-still runtime/assets/bpg_edge.onnx --cache cache
  $B bench held-still runtime/assets/bpg_edge.onnx --cache cache --split test
fi

if [[ $STAGE == all || $STAGE == bench ]]; then
  $B bench latency
  # the hand reach's cost (docs/model.md): the shipped file rewritten with each mode, and the
  # benchmark's own AvatarPoser file likewise, beside the shipped file and AvatarPoser
  W=~/bpg-runs/latency-reach; mkdir -p $W; files=()
  $B bench latency --models avatarposer --frames 10 --workdir $W --no-profile --out $W
  for m in two_bone_arms swing_arms; do
    $B export runtime/assets/bpg_edge.onnx --hand-reach $m --out $W/shipped_$m.onnx
    $B export $W/avatarposer.onnx --hand-reach $m --out $W/avatarposer_$m.onnx
    files+=(--file "reach_$m=$W/shipped_$m.onnx" --file "avatarposer_$m=$W/avatarposer_$m.onnx")
  done
  $B bench latency --models shipped,avatarposer --file shipped_b=runtime/assets/bpg_edge.onnx \
    "${files[@]}" --frames 3000 --threads 1 --modes ort,step --cache cache --workdir $W --reuse \
    --no-profile
  # latency by structure (ninth session, docs/decisions.md): random-weight files of the
  # shipped recipe's structure with one width or depth changed (a 128-sample run each: the
  # weights do not matter), each also with the hand reach, timed in one run
  X=~/bpg-runs/latency-structure; mkdir -p $X
  files=(--file "avatarposer_two_bone_arms=$W/avatarposer_two_bone_arms.onnx")
  S="--set canonical_heading=true --set standardize=true --set aux_head=false"
  for v in "c24:--set channels=24" "c32:--set channels=32" \
           "c24eh64:--set channels=24 --set edge_hidden=64" \
           "c24w60:--set channels=24 --set window=60" \
           "c24rb0:--set channels=24 --set res_blocks=0"; do
    n=${v%%:*}
    [ -f $X/$n.onnx ] || { $B train --config edge $S ${v#*:} --data cache --samples 128 \
      --batch 64 --out $X/$n-run --val-every 1000000 $T && \
      $B export $X/$n-run/last.pt --out $X/$n.onnx; }
    files+=(--file "$n=$X/$n.onnx")
  done
  for m in two_bone_arms swing_arms; do
    $B export $X/c24rb0.onnx --hand-reach $m --out $X/c24rb0_$m.onnx
    files+=(--file "c24rb0_$m=$X/c24rb0_$m.onnx")
  done
  $B bench latency --models shipped,avatarposer "${files[@]}" --frames 3000 --threads 1 \
    --modes ort,step --cache cache --workdir ~/bpg-runs/latency-reach --reuse --no-profile
  $B bench soak --frames 1000000
  $B bench fuzz --cases 10000
  $B bench tracking-loss
  $B bench install-size
  $B bench server-load
  $B bench server-abuse --duration 8 --workers 1,2
  $B bench train-throughput
fi
