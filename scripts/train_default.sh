#!/usr/bin/env bash
# The exact, reproducible recipe of the shipped weights forestlpr_ros/weights/forestlpr_cpu.pt:
# simulate the datasets (deterministic per seed), train the `cpu` preset in two stages,
# evaluate it beside Scan Context and MapClosures, train and evaluate the ablation.
#
#   scripts/train_default.sh            # everything
#   scripts/train_default.sh data       # only the datasets
#   scripts/train_default.sh train      # only training (resumes a stopped run)
#   scripts/train_default.sh evaluate   # evaluation tables + yaw invariance
#   scripts/train_default.sh ablation   # ablation variants (ABLATION_VARIANTS, default single)
#   scripts/train_default.sh levers     # the campaign's short lever runs -> results/levers.md
#   scripts/train_default.sh worlds     # simulate the campaign's 32+ worlds in the background
#   scripts/train_default.sh campaign   # the campaign recipe on every finished world (--resume)
#   scripts/train_default.sh whiten     # fit the campaign checkpoint's descriptor whitening
#   scripts/train_default.sh distill    # teach one pass the yaw-averaged descriptor, whiten it
#   scripts/train_default.sh compress   # session 10: 4 of the 12 blocks, 3 passes
#   scripts/train_default.sh finetune   # session 12: session 10's weights trained further as run
#   scripts/train_default.sh spectrum_head  # the shipped weights: session 12's, head, side view
#   scripts/train_default.sh same_world # session 22: the shipped weights trained further on
#                                       # batches of two worlds (not shipped: no gain)
#
# Sized for a 2-core CPU. Measured 2026-12-15 (the ablation run, same recipe, beside an
# evaluation): simulating the train, validation and evaluation worlds 7 min (two processes),
# BEV cache 12 min, 300 training steps 18 min; the evaluation (4 methods) ~25 min. Every step
# is resumable: finished sequences are skipped, the BEV cache is kept per dataset and
# configuration, training continues from its last checkpoint (--resume).
#
# Worlds: training = seed 101 of every preset, validation (epoch R@1, best checkpoint) = seed
# 201, evaluation = seed 1: three disjoint sets of worlds. Each world has 2 sequences: the
# base route at month 0 and the same route reversed at month 6.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PY:-.venv/bin/python}
# CPU-heavy steps run at the lowest priority: the machine is shared with interactive work
NICE=${NICE:-nice -n 19}
DATA=${DATA:-results/sim_data}         # gitignored (results/); ~1.5 GB
RUNS=${RUNS:-results/train}            # run folders (checkpoints, metrics)
CACHE=${CACHE:-$DATA/.bev_cache}
PRESETS=${PRESETS:-"venman karawatha anymal botanic"}
VAL_PRESETS=${VAL_PRESETS:-$PRESETS}   # the validation worlds (epoch R@1, best checkpoint)
TRAIN_SEEDS=${TRAIN_SEEDS:-101}
TRAIN_SEQUENCES=${TRAIN_SEQUENCES:-2}
TRAIN_SUBMAPS=${TRAIN_SUBMAPS:-100}
VAL_SEED=${VAL_SEED:-201}
VAL_SUBMAPS=${VAL_SUBMAPS:-50}
EVAL_SEED=${EVAL_SEED:-1}
EVAL_SEQUENCES=${EVAL_SEQUENCES:-2}
EVAL_SUBMAPS=${EVAL_SUBMAPS:-200}       # 200: >= 45 intra revisits per sequence
TIME_WINDOW_S=${TIME_WINDOW_S:-30}
STAGE1_STEPS=${STAGE1_STEPS:-200}
STAGE2_STEPS=${STAGE2_STEPS:-100}
FL="$NICE $PY -m forestlpr_ros.cli.main"
# The campaign's worlds: 8 seeds per preset = 32 training worlds, each with 3 sequences (the
# base route at month 0, reversed at month 6, the alternative route at month 14).
CAMPAIGN_SEEDS=${CAMPAIGN_SEEDS:-"101 102 103 104 105 106 107 108"}
CAMPAIGN_SEQUENCES=${CAMPAIGN_SEQUENCES:-3}
CAMPAIGN_SUBMAPS=${CAMPAIGN_SUBMAPS:-100}
LEVER_STEPS=${LEVER_STEPS:-150}
CAMPAIGN_STAGE1_STEPS=${CAMPAIGN_STAGE1_STEPS:-600}
# stage 2 (multi-BEV) lost to the single model in both session-1 tries, and best.pt is taken
# from the last stage only: 0 keeps the campaign on the single model (best.pt of stage 1);
# a later resume with CAMPAIGN_STAGE2_STEPS > 0 continues it into stage 2.
CAMPAIGN_STAGE2_STEPS=${CAMPAIGN_STAGE2_STEPS:-0}
STEP=${1:-all}

simulate() {  # preset seed sequences submaps out  (writes <out>/<preset>/<seq>/...)
  local done="$5/.done_$1_s$2"
  if [ -f "$done" ]; then return; fi
  $FL simulate --preset "$1" --seed "$2" --sequences "$3" --submaps "$4" --out "$5"
  touch "$done"
}

data() {
  for preset in $PRESETS; do
    for seed in $TRAIN_SEEDS; do
      simulate "$preset" "$seed" "$TRAIN_SEQUENCES" "$TRAIN_SUBMAPS" "$DATA/train/${preset}_s$seed"
    done
    simulate "$preset" "$VAL_SEED" 2 "$VAL_SUBMAPS" "$DATA/val/${preset}_s$VAL_SEED"
    # all presets in one root, as `forestlpr evaluate --dataset` reads it
    simulate "$preset" "$EVAL_SEED" "$EVAL_SEQUENCES" "$EVAL_SUBMAPS" "$DATA/eval"
  done
}

train_args() {
  local args=()
  for preset in $PRESETS; do
    for seed in $TRAIN_SEEDS; do args+=(--dataset "$DATA/train/${preset}_s$seed"); done
  done
  for preset in $VAL_PRESETS; do args+=(--val-dataset "$DATA/val/${preset}_s$VAL_SEED"); done
  echo "${args[@]}"
}

# The hyper-parameters of the shipped run (the rest are TrainingConfig defaults).
# positive_iou 0.5 at 2 m voxels: on these sparse 1 s VLP-16 submaps no pair reaches the
# paper's 0.9 (median IoU of submaps < 1 m apart is 0.6); 0.5 keeps 80-90 % of pairs < 3 m
# apart, 57 % at 3-5 m and 21 % at 5-8 m (see docs/model_card.md).
# Negatives > 25 m: 60 m submaps 15 m apart still share much of their content, and mining
# them as hard negatives made a first run (15 m, lr 3e-4, margin 0.3) worse than its random
# initialisation on the validation worlds.
TRAIN_HP=(--batch-size 8 --stage2-batch-size 4 --negatives 3 --margin 0.2
  --lr-stage1 1e-4 --lr-stage2 5e-5 --positive-iou 0.5 --voxel-size 2.0
  --train-set positive_search_radius=5.0 --negative-distance 25
  --mining-refresh-steps 50 --train-set mining_max_samples=400
  --checkpoint-every 25 --steps-per-epoch 50 --val-time-window-s "$TIME_WINDOW_S"
  --num-workers 1 --threads 2 --seed 0)

# -- the training campaign (issue 12) ---------------------------------------------------------

worlds_now() {  # every campaign world, in the foreground; finished worlds are skipped
  for seed in $CAMPAIGN_SEEDS; do
    for preset in $PRESETS; do
      simulate "$preset" "$seed" "$CAMPAIGN_SEQUENCES" "$CAMPAIGN_SUBMAPS" \
        "$DATA/train/${preset}_s$seed"
    done
  done
}

worlds() {  # the same in the background, so that training can run meanwhile
  mkdir -p "$DATA"
  nohup "$0" worlds-now > "$DATA/worlds.log" 2>&1 &
  echo "simulating the campaign worlds in the background (pid $!, log $DATA/worlds.log)"
}

seed_worlds() {  # WORLDS=(--dataset DIR ...): the campaign worlds of the seeds "$1";
  # with "simulate" as "$2" each missing world is simulated first
  WORLDS=()
  for seed in $1; do
    for preset in $PRESETS; do
      local dir="$DATA/train/${preset}_s$seed"
      if [ "${2:-}" = simulate ]; then
        simulate "$preset" "$seed" "$CAMPAIGN_SEQUENCES" "$CAMPAIGN_SUBMAPS" "$dir"
      fi
      WORLDS+=(--dataset "$dir")
    done
  done
}

finished_worlds() {  # --dataset of every campaign world whose simulation has finished
  local args=()
  for seed in $CAMPAIGN_SEEDS; do
    for preset in $PRESETS; do
      local dir="$DATA/train/${preset}_s$seed"
      if [ -f "$dir/.done_${preset}_s$seed" ]; then args+=(--dataset "$dir"); fi
    done
  done
  echo "${args[@]}"
}

val_args() {
  for preset in $VAL_PRESETS; do echo --val-dataset "$DATA/val/${preset}_s$VAL_SEED"; done
}

# Levers, each a short stage-1 run on the shipped run's data (TRAIN_SEEDS) with the same
# images per step (40): the paper's triplets (8 x (1 + 1 + 3)) against a loss over every
# pair of 20 places x 2 views, then augmentation, then the convolutional and the polar stems.
LEVER_COMMON=(--stage2-steps 0 --lr-stage1 1e-4 --positive-iou 0.5 --voxel-size 2.0
  --train-set positive_search_radius=5.0 --negative-distance 25
  --mining-refresh-steps 50 --train-set mining_max_samples=400
  --checkpoint-every 25 --steps-per-epoch 25 --val-time-window-s "$TIME_WINDOW_S"
  --num-workers 1 --threads "${LEVER_THREADS:-2}" --seed 0)
AUGMENT=(--shift-m 3 --occlusion-probability 0.5 --density-dropout 0.1 --density-noise 0.1
  --slice-jitter 0.3)
declare -A LEVERS=(
  [triplet]="--batch-size 8 --negatives 3 --margin 0.2"
  [multi_similarity]="--loss multi_similarity --batch-size 20 --views-per-place 2"
  [infonce]="--loss infonce --batch-size 20 --views-per-place 2 --temperature 0.07"
  [multi_similarity_aug]="--loss multi_similarity --batch-size 20 --views-per-place 2 ${AUGMENT[*]}"
  [multi_similarity_aug_conv]="--loss multi_similarity --batch-size 20 --views-per-place 2 ${AUGMENT[*]} --set model.stem=conv"
  [multi_similarity_aug_polar]="--loss multi_similarity --batch-size 20 --views-per-place 2 ${AUGMENT[*]} --set model.stem=polar"
)
LEVER_ORDER=${LEVER_ORDER:-"triplet multi_similarity infonce multi_similarity_aug multi_similarity_aug_conv"}

levers() {  # LEVER_ORDER picks some (two invocations may run side by side)
  for lever in $LEVER_ORDER; do
    # shellcheck disable=SC2046,SC2086
    $FL train $(train_args) --cache-dir "$CACHE" --out "$RUNS/lever_$lever" --preset cpu \
      --stage1-steps "$LEVER_STEPS" "${LEVER_COMMON[@]}" ${LEVERS[$lever]} --resume --no-progress
  done
  mkdir -p results
  $PY -m forestlpr_ros.training.curves "$RUNS"/lever_* > results/levers.md
  cat results/levers.md
}

# The campaign recipe (the levers that moved the curve in session 1): multi-similarity over
# 20 places x 2 views, BEV augmentation, DeiT's patch embedding (the convolutional stem hurt:
# held-out intra R@1 25 vs 39); on every finished world.
CAMPAIGN_STEM=${CAMPAIGN_STEM:-patch}  # model.stem of the campaign's model
CAMPAIGN_POOLING=${CAMPAIGN_POOLING:-gem}  # model.pooling (rings: polar stem only)
CAMPAIGN_OUT=${CAMPAIGN_OUT:-$RUNS/campaign}
CAMPAIGN_HP=(--loss multi_similarity --batch-size 20 --stage2-batch-size 8 --views-per-place 2
  "${AUGMENT[@]}" --set model.stem="$CAMPAIGN_STEM" --set model.pooling="$CAMPAIGN_POOLING"
  --lr-stage1 1e-4 --lr-stage2 5e-5 --positive-iou 0.5 --voxel-size 2.0
  --train-set positive_search_radius=5.0 --negative-distance 25
  --mining-refresh-steps 50 --train-set mining_max_samples=400
  --checkpoint-every 25 --steps-per-epoch 50 --val-time-window-s "$TIME_WINDOW_S"
  --num-workers 1 --threads "${CAMPAIGN_THREADS:-2}" --seed 0)

# CAMPAIGN_INIT=FILE starts a new run folder from a checkpoint (e.g. the shipped weights:
# a run of an earlier session whose state is gone continues from what was shipped) or from
# another run's train_state.pt (its model at the step it was saved: session 5 continued
# campaign_rings at step 275 on 13 worlds as campaign_rings13).
CAMPAIGN_INIT=${CAMPAIGN_INIT:-}

campaign() {
  local init=()
  if [ -n "$CAMPAIGN_INIT" ]; then init=(--init-from "$CAMPAIGN_INIT"); fi
  # shellcheck disable=SC2046
  $FL train $(finished_worlds) $(val_args) --cache-dir "$CACHE" --out "$CAMPAIGN_OUT" \
    --preset cpu --stage1-steps "$CAMPAIGN_STAGE1_STEPS" \
    --stage2-steps "$CAMPAIGN_STAGE2_STEPS" "${CAMPAIGN_HP[@]}" "${init[@]}" --resume \
    --no-progress
}

# The learned whitening of the campaign's best checkpoint, fitted in closed form on every
# finished training world (matching pairs < 3 m apart): $CAMPAIGN_OUT/whitened.pt.
whiten() {
  # shellcheck disable=SC2046
  $NICE $PY -m forestlpr_ros.training.whitening --checkpoint "$CAMPAIGN_OUT/best.pt" \
    $(finished_worlds) --cache-dir "$CACHE" --out "$CAMPAIGN_OUT/whitened.pt" \
    --time-window-s "$TIME_WINDOW_S" --threads "${CAMPAIGN_THREADS:-2}"
}

# The yaw-averaged teacher distilled into one forward pass (forestlpr_ros.training.distill):
# the teacher (DISTILL_TEACHER, default the shipped weights) run with DISTILL_PHASES turns
# inside a polar sector gives each cached BEV of the campaign's first 16 worlds its target;
# the student, the same network with one phase, learns it from randomly turned copies; then
# its whitening is fitted on the same worlds: $RUNS/distill/whitened.pt; with
# DISTILL_CANONICAL K > 0 (default 0: the shipped weights have none), also the same weights
# with model.canonical_yaw K: $RUNS/distill/canonical.pt. The shipped weights: two rounds, the
# second with DISTILL_TEACHER=<the first's whitened.pt>.
DISTILL_TEACHER=${DISTILL_TEACHER:-forestlpr_ros/weights/forestlpr_cpu.pt}
DISTILL_SEEDS=${DISTILL_SEEDS:-"101 102 103 104"}
DISTILL_PHASES=${DISTILL_PHASES:-4}
DISTILL_STEPS=${DISTILL_STEPS:-500}
DISTILL_OUT=${DISTILL_OUT:-$RUNS/distill}
DISTILL_CANONICAL=${DISTILL_CANONICAL:-0}

distill() {
  seed_worlds "$DISTILL_SEEDS"
  $NICE $PY -m forestlpr_ros.training.distill --checkpoint "$DISTILL_TEACHER" "${WORLDS[@]}" \
    --cache-dir "$CACHE" --out "$DISTILL_OUT" --phases "$DISTILL_PHASES" \
    --steps "$DISTILL_STEPS" --batch-size 16 --lr 1e-4 --threads "${CAMPAIGN_THREADS:-2}" \
    --resume
  $NICE $PY -m forestlpr_ros.training.whitening --checkpoint "$DISTILL_OUT/last.pt" \
    "${WORLDS[@]}" --cache-dir "$CACHE" --out "$DISTILL_OUT/whitened.pt" \
    --time-window-s "$TIME_WINDOW_S" --threads "${CAMPAIGN_THREADS:-2}"
  if [ "$DISTILL_CANONICAL" -gt 0 ]; then
    $PY -m forestlpr_ros.training.canonical --checkpoint "$DISTILL_OUT/whitened.pt" \
      --order "$DISTILL_CANONICAL" --out "$DISTILL_OUT/canonical.pt"
  fi
}

earlier_weights() {  # file commit out: prints file if given, else writes commit's shipped weights to out
  if [ -n "$1" ]; then echo "$1"; return; fi
  git show "$2:forestlpr_ros/weights/forestlpr_cpu.pt" > "$3"
  echo "$3"
}

# The shipped weights since session 10 (forestlpr_ros.training.distill --blocks --mimic): the
# session-8 weights (COMPRESS_TEACHER, read from git when unset) compressed to the transformer
# blocks COMPRESS_BLOCKS of their 12, the teacher describing the student's own turned and
# moved input each step, in its whitened space (the whitening kept), on the 24 training
# worlds of seeds 101-106; then model.heading_shifts [2.0] turned on (the descriptor averaged
# over the BEV and its copies moved 1 m ahead and behind; three passes of the 4-block
# network cost about what one of the teacher's did): $COMPRESS_OUT/shipped.pt. Measured
# 2026-12-17 on the 2-core Skylake: 1.0-1.2 s per step alone (24 min for 1200 steps; 1.3-1.9
# beside evaluations); the 6-block variant (COMPRESS_BLOCKS=1,2,3,4,7,12) 1.2-1.3 s.
COMPRESS_TEACHER=${COMPRESS_TEACHER:-}
COMPRESS_TEACHER_COMMIT=${COMPRESS_TEACHER_COMMIT:-0367ceb}
COMPRESS_SEEDS=${COMPRESS_SEEDS:-"101 102 103 104 105 106"}
COMPRESS_BLOCKS=${COMPRESS_BLOCKS:-1,2,7,12}
COMPRESS_STEPS=${COMPRESS_STEPS:-1200}
COMPRESS_OUT=${COMPRESS_OUT:-$RUNS/compress}

compress() {
  mkdir -p "$COMPRESS_OUT"
  local teacher
  teacher=$(earlier_weights "$COMPRESS_TEACHER" "$COMPRESS_TEACHER_COMMIT" "$COMPRESS_OUT/teacher.pt")
  seed_worlds "$COMPRESS_SEEDS"
  $NICE $PY -m forestlpr_ros.training.distill --checkpoint "$teacher" "${WORLDS[@]}" \
    --cache-dir "$CACHE" --out "$COMPRESS_OUT" --phases 1 --whitened --mimic \
    --blocks "$COMPRESS_BLOCKS" --student-shift-m 1.5 --steps "$COMPRESS_STEPS" \
    --batch-size 16 --lr 1e-4 --threads "${CAMPAIGN_THREADS:-2}" --resume
  $PY -m forestlpr_ros.training.settings --checkpoint "$COMPRESS_OUT/last.pt" \
    --set 'heading_shifts=[2.0]' --out "$COMPRESS_OUT/shipped.pt"
}

# The shipped weights since session 12: the session-10 weights (FINETUNE_FROM, read from git
# when unset) trained further *as the node runs them* (model.heading_shifts [2.0]: the loss
# sees the three-pass average), with multi-similarity over 16 places x 2 views, shifts of up
# to 1.5 m, a 60-degree sector blanked with probability 0.3 and density dropout 0.05, lr
# 2e-5, on the 12 worlds of seeds 101-103; the checkpoint is the best validation score on
# worlds with intra-sequence revisits (karawatha, anymal, venman of seed 211, 2 x 200
# submaps, simulated here). Measured 2026-12-17 on the 2-core AMD EPYC: 3.3 s per step with
# the validation every 50 steps (600 steps 33 min), the BEV cache 4 min.
FINETUNE_FROM=${FINETUNE_FROM:-}
FINETUNE_FROM_COMMIT=${FINETUNE_FROM_COMMIT:-e0b9d3c}
FINETUNE_SEEDS=${FINETUNE_SEEDS:-"101 102 103"}
FINETUNE_STEPS=${FINETUNE_STEPS:-600}
FINETUNE_VAL_PRESETS=${FINETUNE_VAL_PRESETS:-"karawatha anymal venman"}
FINETUNE_OUT=${FINETUNE_OUT:-$RUNS/finetune}

validation_worlds() {  # the worlds that pick the best step: seed 211, 2 x 200 submaps
  for preset in $FINETUNE_VAL_PRESETS; do
    simulate "$preset" 211 2 200 "$DATA/val211"
  done
}

finetune() {
  mkdir -p "$FINETUNE_OUT"
  local start
  start=$(earlier_weights "$FINETUNE_FROM" "$FINETUNE_FROM_COMMIT" "$FINETUNE_OUT/start.pt")
  seed_worlds "$FINETUNE_SEEDS" simulate
  validation_worlds
  # the model settings of session 12's run pinned: the shipped config has since gained the
  # spectrum head (session 15) and two yaw phases (session 18), which that run had not
  $FL train --config config/forestlpr.yaml --set model.depth=4 --set 'model.levels=[2,3,4]' \
    --set model.stem=polar --set model.pooling=rings --set model.whitening=true \
    --set model.yaw_phases=1 --set model.ring_spectrum=0 --set model.ring_spectrum_dim=0 \
    --set model.ring_spectrum_reduce=false \
    --set 'model.heading_shifts=[2.0]' "${WORLDS[@]}" --val-dataset "$DATA/val211" \
    --out "$FINETUNE_OUT" --cache-dir "$CACHE" --init-from "$start" \
    --stage1-steps "$FINETUNE_STEPS" --stage2-steps 0 --loss multi_similarity \
    --batch-size 16 --views-per-place 2 --lr-stage1 2e-5 --positive-iou 0.5 \
    --negative-distance 25 --train-set positive_search_radius=5.0 \
    --mining-refresh-steps 100 --train-set mining_max_samples=600 --checkpoint-every 25 \
    --steps-per-epoch 50 --val-time-window-s "$TIME_WINDOW_S" --threads 2 --shift-m 1.5 \
    --occlusion-probability 0.3 --density-dropout 0.05 --resume
}

# The shipped weights since session 17: the session-12 weights (SPECTRUM_FROM, read from git
# when unset), run with SPECTRUM_PHASES yaw phases (model.yaw_phases; 2 since session 18: each
# heading copy also turned by half a polar sector, six passes) and a learned head on their
# ring spectra (forestlpr_ros.training.spectrum_head:
# 256 axes, w 0.7, supervised contrastive with same-world negatives > 8 m plus the
# global-threshold loss (weight 1), the head's own reduction of the tokens learnt with it
# (--learn-reduce), lr 1e-4, 3000 steps on frozen features of the 16 worlds of seeds 101-104,
# the best validation step on the seed-211 worlds kept): $SPECTRUM_OUT/shipped.pt. Session
# 16's head: the same without --learn-reduce and with --steps 4000; session 15's: also
# --threshold-weight 0 --steps 3000. Measured 2026-12-18 on the 2-core AMX Xeon: 17 min for
# the fit (the description of 6000 cached submaps with their tokens, 3 GB, included); with
# two phases (6 GB of tokens) 37 min, the shipped weights to the bit (session 18);
# session 16's recipe 1 min 3 s there, 4 min 6 s on the 2-core AMD EPYC. The result is the
# same to the last bit only on the same CPU kind (the fp32 kernels differ between them).
# Then the side view (session 24, the shipped default: SPECTRUM_SIDE_VIEW=0.35 with
# SPECTRUM_SIDE_FORM=tokens): model.side_view 0.35, the descriptor pooled from the network's
# own tokens of the side sectors (front and rear 120 degrees left out) beside the whole one,
# the two projected back on 768 axes fitted on the descriptors of the same 16 worlds
# (forestlpr_ros.training.side_view; the network's weights as they were; 3 min 15 s on the
# 2-core AMX Xeon): $SPECTRUM_OUT/shipped_side.pt, the shipped file (digest
# dd8cbb0aabe10c53) once `evaluate` has recorded its operating point. SPECTRUM_SIDE_FORM=passes
# with SPECTRUM_SIDE_VIEW=0.5 is session 23's form (the blanked BEV through the network
# again, twelve passes, 6 min); SPECTRUM_SIDE_VIEW=0 stops at the head (session 18's file).
SPECTRUM_FROM=${SPECTRUM_FROM:-}
SPECTRUM_FROM_COMMIT=${SPECTRUM_FROM_COMMIT:-5577e03}
SPECTRUM_SEEDS=${SPECTRUM_SEEDS:-"101 102 103 104"}
SPECTRUM_OUT=${SPECTRUM_OUT:-$RUNS/spectrum_head}
SPECTRUM_PHASES=${SPECTRUM_PHASES:-2}
SPECTRUM_SIDE_VIEW=${SPECTRUM_SIDE_VIEW:-0.35}
SPECTRUM_SIDE_FORM=${SPECTRUM_SIDE_FORM:-tokens}

spectrum_head() {
  mkdir -p "$SPECTRUM_OUT"
  local start
  start=$(earlier_weights "$SPECTRUM_FROM" "$SPECTRUM_FROM_COMMIT" "$SPECTRUM_OUT/start.pt")
  if [ "$SPECTRUM_PHASES" != 1 ]; then
    $PY -m forestlpr_ros.training.settings --checkpoint "$start" \
      --set "yaw_phases=$SPECTRUM_PHASES" --out "$SPECTRUM_OUT/start_phases.pt"
    start="$SPECTRUM_OUT/start_phases.pt"
  fi
  seed_worlds "$SPECTRUM_SEEDS" simulate
  validation_worlds
  $NICE $PY -m forestlpr_ros.training.spectrum_head --checkpoint "$start" "${WORLDS[@]}" \
    --val-dataset "$DATA/val211" --cache-dir "$CACHE" --out "$SPECTRUM_OUT/shipped.pt" \
    --dim 256 --weight 0.7 --steps 3000 --lr 1e-4 --threshold-weight 1 --learn-reduce \
    --time-window-s "$TIME_WINDOW_S" --threads "${CAMPAIGN_THREADS:-2}" --json > "$SPECTRUM_OUT/fit.json"
  if [ "$SPECTRUM_SIDE_VIEW" != 0 ]; then
    local form=()
    [ "$SPECTRUM_SIDE_FORM" = tokens ] && form=(--tokens)
    $NICE $PY -m forestlpr_ros.training.side_view --checkpoint "$SPECTRUM_OUT/shipped.pt" \
      "${WORLDS[@]}" --cache-dir "$CACHE" --weight "$SPECTRUM_SIDE_VIEW" --blank-deg 120 \
      "${form[@]}" --threads "${CAMPAIGN_THREADS:-2}" --out "$SPECTRUM_OUT/shipped_side.pt" \
      --json > "$SPECTRUM_OUT/side_view.json"
  fi
}

train() {
  # shellcheck disable=SC2046
  $FL train $(train_args) --cache-dir "$CACHE" --out "$RUNS/cpu" --preset cpu \
    --stage1-steps "$STAGE1_STEPS" --stage2-steps "$STAGE2_STEPS" "${TRAIN_HP[@]}" \
    --resume
  mkdir -p forestlpr_ros/weights
  cp "$RUNS/cpu/best.pt" forestlpr_ros/weights/forestlpr_cpu.pt
}

EVAL_ARGS=(--dataset "$DATA/eval" --time-window-s "$TIME_WINDOW_S" --cache-dir "$DATA/eval_cache")

evaluate() {
  mkdir -p results
  $FL evaluate "${EVAL_ARGS[@]}" --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt \
    --out results/eval_cpu --json > results/eval_cpu.json
  # the weights' pooled max-F1 threshold, recorded in their metadata; the shipped pipeline
  # keeps policy.distance_threshold 2.0 (the re-ranking and the verification decide);
  # OPERATING_POINT=gate makes the max-F1 threshold the gate instead
  local record=(--record-only)
  [ "${OPERATING_POINT:-record}" = gate ] && record=()
  $PY -m forestlpr_ros.training.operating_point "${record[@]}" \
    --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt --results results/eval_cpu/results.json
  $PY -m forestlpr_ros.training.yaw --checkpoint forestlpr_ros/weights/forestlpr_cpu.pt \
    --dataset "$DATA/eval" --count 8 --angles 8 --json > results/yaw_cpu.json
}

ablation() {
  # Paper Table 4 on our data. Each variant gets the shipped run's stage 1 (the single BEV of
  # the whole band) and the same stage 2 (steps, learning rate, batches, mining); only the
  # stage-2 model differs. `single` keeps the one band image in stage 2 too. Where the
  # shipped run's stage1.pt is not at hand (a fresh clone), the variant trains the same
  # stage 1 itself (same data, seed and steps).
  local stage1="$RUNS/cpu/stage1.pt"
  for variant in ${ABLATION_VARIANTS:-single}; do
    local init=(--stage1-steps "$STAGE1_STEPS")
    if [ -f "$stage1" ]; then init=(--stage1-steps 0 --init-from "$stage1"); fi
    # shellcheck disable=SC2046
    $FL train $(train_args) --cache-dir "$CACHE" --out "$RUNS/$variant" --preset cpu \
      --variant "$variant" "${init[@]}" --stage2-steps "$STAGE2_STEPS" "${TRAIN_HP[@]}" \
      --resume
  done
  mkdir -p results/ablation
  cp forestlpr_ros/weights/forestlpr_cpu.pt results/ablation/paper.pt
  for variant in ${ABLATION_VARIANTS:-single}; do
    cp "$RUNS/$variant/best.pt" "results/ablation/$variant.pt"
  done
  $FL evaluate "${EVAL_ARGS[@]}" --ablation --checkpoint results/ablation \
    --out results/eval_ablation --json > results/eval_ablation.json
}

# Session 22's lever (not shipped): the shipped file as the node runs it (six passes, head and
# whitening as fitted) trained further with multi-similarity on batches of 16 places of
# SAME_WORLD_BATCH worlds (training.batch_worlds) and negatives from 8 m, on the 32 worlds of
# seeds 101-108; SAME_WORLD_HEAD=true trains the head with the network (training.train_head).
# Every variant lost validation within 50 steps (model card, session 22).
SAME_WORLD_OUT=${SAME_WORLD_OUT:-$RUNS/same_world}
SAME_WORLD_STEPS=${SAME_WORLD_STEPS:-600}
SAME_WORLD_LR=${SAME_WORLD_LR:-2e-5}
SAME_WORLD_BATCH=${SAME_WORLD_BATCH:-2}
SAME_WORLD_HEAD=${SAME_WORLD_HEAD:-false}

same_world() {
  mkdir -p "$SAME_WORLD_OUT"
  seed_worlds "$CAMPAIGN_SEEDS" simulate
  validation_worlds
  $FL train --config config/forestlpr.yaml --set model.depth=4 --set 'model.levels=[2,3,4]' \
    --set model.stem=polar --set model.pooling=rings --set model.whitening=true \
    --set model.yaw_phases=2 --set model.ring_spectrum=0.7 --set model.ring_spectrum_dim=256 \
    --set model.ring_spectrum_reduce=true --set 'model.heading_shifts=[2.0]' "${WORLDS[@]}" \
    --val-dataset "$DATA/val211" --out "$SAME_WORLD_OUT" --cache-dir "$CACHE" \
    --init-from forestlpr_ros/weights/forestlpr_cpu.pt --stage1-steps "$SAME_WORLD_STEPS" \
    --stage2-steps 0 --loss multi_similarity --batch-size 16 --views-per-place 2 \
    --lr-stage1 "$SAME_WORLD_LR" --positive-iou 0.5 --negative-distance 8 \
    --train-set positive_search_radius=5.0 --train-set batch_worlds="$SAME_WORLD_BATCH" \
    --train-set train_head="$SAME_WORLD_HEAD" --mining-refresh-steps 100 \
    --train-set mining_max_samples=1600 --checkpoint-every 25 --steps-per-epoch 50 \
    --val-time-window-s "$TIME_WINDOW_S" --threads 2 --shift-m 1.5 \
    --occlusion-probability 0.3 --density-dropout 0.05 --resume
}

case "$STEP" in
  data) data ;;
  train) train ;;
  evaluate) evaluate ;;
  ablation) ablation ;;
  levers) levers ;;
  worlds) worlds ;;
  worlds-now) worlds_now ;;
  campaign) campaign ;;
  whiten) whiten ;;
  distill) distill ;;
  compress) compress ;;
  finetune) finetune ;;
  spectrum_head) spectrum_head ;;
  same_world) same_world ;;
  all) data; train; evaluate; ablation ;;
  *) echo "usage: $0 [all|data|train|evaluate|ablation|levers|worlds|campaign|whiten|distill|compress|finetune|spectrum_head|same_world]" >&2; exit 2 ;;
esac
