#!/usr/bin/env bash
# The toy models on a trained tiny 3DFM: the exact commands behind docs/models.md.
#
#   [BB=DIR] [D=DIR] [R=DIR] [C=DIR] bash docs/train_toy.sh [STEP ...]
#
# BB: the 3DFM (default data/checkpoints/backbone_toy_v2); D: the mined toy world (default
# data/toy112); R: the runs (default runs/toy); C: the feature caches (default data/cache/toy).
# The script works from the repository root, so relative paths, the defaults included, are
# relative to it wherever it is started from.
#
# STEP: features_1to1 z3d_s1 z3d_s2 dd_s1 dd_s2 lvsm (default: all, in that order); features_2to4
# caches the 2->4 samples too, for longer stage-2 runs (--features, as in z3d_s1).
# The camera-conditioning runs (docs/models.md): features_1to1, z3d_ablation (four 400-step arms:
# rays_prior, pose12, rays, rays_warp), features_2to4_1600, z3d_rays_s1, z3d_rays_s2, z3d_warp_s1;
# the objective's (decoded-depth loss): features_more_1to1, z3d_objective_ablation; the output's
# (velocity or clean tokens): z3d_prediction_ablation, z3d_residual_abl_s2,
# z3d_residual_s1, z3d_residual_s2, z3d_residual_seed1; edges: z3d_grad_ablation; more rooms: world_600, features_1to1_600,
# z3d_residual600_s1, z3d_residual600_s2, z3d_residual600_s1_ema99;
# the shipped Z3D: features_1to1, z3d_prediction_ablation, features_2to4_1600, z3d_residual_abl_s2;
# the one shipped before it: features_1to1, features_2to4_1600, z3d_warp_s1, z3d_warp_s2; follow-ups: dd_s1_long,
# dd_s2_long, z3d_warp_dl10_s1, z3d_warp_dl10_s2; chosen on validation rooms: world_val, world_600,
# features_1to1_600_6400, z3d_regularisation; DD with the rays: dd_rays_s1, dd_rays_s2; and an output
# convolution: dd_conv_s1, dd_conv_s2; and the rendered view's depth: dd_render_s1, dd_render_s2 (at Z3D's
# recipe: dd_render400_s1, dd_render400_s2; untrained: dd_render_init; half at sigma = 1 for 1200
# steps: dd_render_one50_1200_s1, dd_render_one50_1200_s2); the rendered
# view (the shipped Z3D): features_1to1_render, z3d_render_s1, features_2to4_1600_render, z3d_render_s2;
# its untrained start: z3d_render_init; five times as long: z3d_render2000_s1,
# z3d_render2000_s2; with 8 DiT blocks: z3d_render_depth8_s1; with the clean-token
# MSE: z3d_render_x0_s1; at five times the learning rate: z3d_render_lr1e3_s1; with the training
# sigmas drawn nearer 1: z3d_render_lm1_s1; with a share of them at exactly 1: half,
# z3d_render_one50_s1 (its stage 2: z3d_render_one50_s2; 1200 steps: z3d_render_one50_1200_s1, its stage 2:
# z3d_render_one50_1200_s2; continued to 2400: z3d_render_one50_c2400_s1, z3d_render_one50_c2400_s2;
# three quarters: z3d_render_one75_1200_s1, z3d_render_one75_1200_s2; nine tenths:
# z3d_render_one90_1200_s1, z3d_render_one90_1200_s2; the depth L1 free of a per-view
# scale: z3d_render_one50_si_1200_s1, z3d_render_one50_si_1200_s2; of a scale and shift:
# z3d_render_one50_ssi_1200_s1, z3d_render_one50_ssi_1200_s2),
# all (a regressor of the conditional mean), z3d_render_one100_s1 (1200 steps:
# z3d_render_one100_1200_s1; on 600 rooms: world_600 features_1to1_600_6400_render
# z3d_render_one100_600_s1) (THREADS=2 where one runs alone); the shipped Z3D's error head: z3d_error_head;
# its gated depth refiner and error head (the shipped ones), fitted on rooms the denoiser never saw:
# world_600 z3d_refine (GATE= empty: the ungated refiner of models.md, into error_head_v2).
# BF16=1 encodes the caches under bf16 autocast (only where the CPU has AMX; fp32 elsewhere).
# Re-runnable: a finished run (OUT/model/config.json) is skipped, a begun one (a non-empty OUT)
# resumes from its last checkpoint (from step 0 when it has none: `z3d train` refuses a non-empty
# OUT without --resume), a finished feature cache is kept. Each step's wall time goes to $R/train_toy.log.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

BB=${BB:-data/checkpoints/backbone_toy_v2}
D=${D:-data/toy112}
R=${R:-runs/toy}
C=${C:-data/cache/toy}
export OMP_NUM_THREADS=1 # one torch thread per run is fastest for these sizes on 2 cores
LOG=$R/train_toy.log
mkdir -p "$R" "$C"

timed() { # NAME CMD...: run CMD, log its start, end and wall time
  local name=$1 start
  shift
  start=$(date +%s)
  echo "$(date -u +%FT%TZ) start $name: $*" >>"$LOG"
  "$@"
  echo "$(date -u +%FT%TZ) done $name in $(($(date +%s) - start)) s" >>"$LOG"
}

train() { # OUT CMD...: skip a finished run, resume a begun one
  local out=$1
  shift
  if [[ -f $out/model/config.json ]]; then
    echo "skip $out (finished)"
  elif [[ -d $out && -n $(ls -A "$out") ]]; then
    timed "$(basename "$out")" "$@" --resume
  else
    timed "$(basename "$out")" "$@"
  fi
}

features() { # SETTING SPLIT
  [[ -f $C/toy_$1_$2/index.json ]] && { echo "skip cache $1 $2 (finished)"; return; }
  timed "features_$1_$2" z3d features --backbone "$BB" --data "$D" --split "$2" --setting "$1" \
    --out "$C/toy_$1_$2" ${BF16:+--bf16} --batch-size 16
}

step_features_1to1() { features 1to1 train && features 1to1 test; }
step_features_2to4() { features 2to4 train && features 2to4 test; }

# Z3D from the feature caches (the same samples as on the fly, each encoded once). A cached
# 1->1 step of batch 16 is 0.76 s here (on the fly 1.4 s), so with the cache's ~6 minutes
# 3000 steps fit the 45-minute budget (the preset's 4000 do not).
step_z3d_s1() {
  train "$R/z3d_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train" --out "$R/z3d_s1" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=3000
}
# Stage 2 on the fly: 1200 steps of batch 4 are 4800 samples, fewer than one epoch of the 7559
# 2->4 train samples, so a cache (~25 min to encode every sample's 6 views) would cost more than
# it saves. 1.2 s a step here.
step_z3d_s2() {
  train "$R/z3d_s2" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" --init "$R/z3d_s1/model" \
    --out "$R/z3d_s2" --threads 1 --set train.seed=0 --set train.steps=1200
}

# DD on the fly: the task keeps each sample's 3DFM depth patches in memory, so after the first
# epoch a step costs only the denoiser. Stage 1: 2000 steps (~28 min); stage 2's first epoch is
# 1890 steps of 4 samples, each encoded once (~1.6 s a step), so 600 steps (~16 min) fit.
step_dd_s1() {
  train "$R/dd_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_s1" --threads 1 --steps 2000
}
step_dd_s2() {
  train "$R/dd_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" --init "$R/dd_s1/model" \
    --out "$R/dd_s2" --threads 1 --steps 600
}

# Camera conditioning at equal compute: stage 1 (1->1), 400 steps x 16 from the cache, seed 0, EMA
# 0.99 (a 400-step run needs a short average), one arm per DiTConfig.camera_conditioning.
step_z3d_ablation() {
  local c
  for c in rays_prior pose12 rays rays_warp; do
    train "$R/abl_$c" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
      --features "$C/toy_1to1_train" --out "$R/abl_$c" --threads 1 \
      --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=400 \
      --set train.val_every=200 --set train.ckpt_every=100 --set train.ema_decay=0.99 \
      --set model.dit.camera_conditioning=$c
  done
}
# rays_prior trained longer (docs/models.md): 1400 stage-1 steps from the cache, then stage 2 from a cache of
# 1600 random 2->4 sequences (a full 2->4 cache would take ~45 min on 2 AVX2 cores).
step_features_2to4_1600() {
  [[ -f $C/toy_2to4_train_1600/index.json ]] && { echo "skip cache 2to4 1600 (finished)"; return; }
  timed features_2to4_1600 z3d features --backbone "$BB" --data "$D" --split train --setting 2to4 \
    --length 1600 --out "$C/toy_2to4_train_1600" ${BF16:+--bf16} --batch-size 8
}
step_z3d_rays_s1() {
  train "$R/ship_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train" --out "$R/ship_s1" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=1400 \
    --set train.val_every=700 --set train.ckpt_every=100 --set model.dit.camera_conditioning=rays_prior
}
# The ablation's winner trained long (stage 1 of the shipped Z3D).
step_z3d_warp_s1() {
  train "$R/warp_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train" --out "$R/warp_s1" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=3000 \
    --set train.val_every=1000 --set train.ckpt_every=100 --set model.dit.camera_conditioning=rays_warp
}
step_z3d_rays_s2() {
  train "$R/ship_s2" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" \
    --features "$C/toy_2to4_train_1600" --init "$R/ship_s1/model" --out "$R/ship_s2" --threads 1 \
    --set train.seed=0 --set train.steps=300 --set train.ckpt_every=100 \
    --set model.dit.camera_conditioning=rays_prior
}

# The training objective at equal compute (docs/models.md#the-decoded-depth-loss-at-equal-compute):
# the rays_warp arm of z3d_ablation plus the decoded-depth loss at weights 1, 10 and 100, 8 blocks
# (weight 1), and 400 more rooms (the backbone's seed-10000 rooms, D_MORE, cached as 9000 samples).
abl_warp() { # NAME [--set ...]: a 400-step rays_warp arm as in z3d_ablation
  local name=$1
  shift
  train "$R/$name" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train" --out "$R/$name" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=400 \
    --set train.val_every=200 --set train.ckpt_every=100 --set train.ema_decay=0.99 \
    --set model.dit.camera_conditioning=rays_warp "$@"
}
step_features_more_1to1() {
  [[ -f $C/toy_more_1to1_train/index.json ]] && { echo "skip cache more 1to1 (finished)"; return; }
  timed features_more_1to1 z3d features --backbone "$BB" --data "${D_MORE:-data/toy112_more}" --split train \
    --setting 1to1 --length 9000 --out "$C/toy_more_1to1_train" ${BF16:+--bf16} --batch-size 16
}
step_z3d_objective_ablation() {
  abl_warp abl_rays_warp_dl1 --set depth_loss_weight=1.0
  abl_warp abl_rays_warp_dl10 --set depth_loss_weight=10.0
  abl_warp abl_rays_warp_dl100 --set depth_loss_weight=100.0
  abl_warp abl_rays_warp_dl1_d8 --set depth_loss_weight=1.0 --set model.dit.depth=8
  abl_warp abl_rays_warp_more --set "data.extra_features=[\"$C/toy_more_1to1_train\"]"
}
# What the DiT's output means at equal compute (docs/models.md#velocity-or-clean-tokens): the
# decoded-depth-loss arm above (velocity, the paper's), the clean tokens (x-prediction with the
# velocity loss), and the clean tokens as a correction of the warped source token.
step_z3d_prediction_ablation() {
  abl_warp abl_rays_warp_dl10 --set depth_loss_weight=10.0
  abl_warp abl_warp_sample_dl10 --set depth_loss_weight=10.0 --set model.dit.prediction=sample
  abl_warp abl_warp_residual_dl10 --set depth_loss_weight=10.0 --set model.dit.prediction=sample \
    --set model.dit.warp_residual=true
}
# Its winner (the warp residual; clean tokens alone are level with it) at stage 2: the 400-step
# arm, then the shipped stage-2 recipe, a first look at 2->4 (needs features_2to4_1600); and
# trained longer at stage 1 (1500 steps with the loss).
RESIDUAL=(--set model.dit.prediction=sample --set model.dit.warp_residual=true)
step_z3d_residual_abl_s2() { warp_s2 residual_abl_s2 abl_warp_residual_dl10 "${RESIDUAL[@]}"; }
# The shipped stage 1 with another training seed: how much of a difference between arms is the seed's.
step_z3d_residual_seed1() {
  abl_warp abl_warp_residual_dl10_seed1 --set depth_loss_weight=10.0 --set train.seed=1 "${RESIDUAL[@]}"
}
# The decoded depth's edges: the residual arm with the gradient-matching term of the decoded
# log-depth residual (depth_grad_loss_weight) beside its L1.
step_z3d_grad_ablation() {
  abl_warp abl_warp_residual_dl10_g10 --set depth_loss_weight=10.0 --set depth_grad_loss_weight=10.0 "${RESIDUAL[@]}"
  abl_warp abl_warp_residual_dl10_g100 --set depth_loss_weight=10.0 --set depth_grad_loss_weight=100.0 "${RESIDUAL[@]}"
}
residual_s1() { # NAME DATA CACHE [--set ...]: the residual arm's recipe for 1500 steps, EMA 0.998 (the preset's)
  local name=$1 data=$2 cache=$3
  shift 3
  train "$R/$name" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$data" \
    --features "$cache" --out "$R/$name" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=1500 \
    --set train.val_every=500 --set train.ckpt_every=100 --set model.dit.camera_conditioning=rays_warp \
    --set depth_loss_weight=10.0 "${RESIDUAL[@]}" "$@"
}
step_z3d_residual_s1() { residual_s1 residual_s1 "$D" "$C/toy_1to1_train"; }
# More rooms against over-fitting: the same 1500 steps on 600 train rooms, D's 200 (linked) and
# 400 more rendered with the same seed into D600 (default data/toy112_600, beside D).
D600=${D600:-data/toy112_600}
step_world_600() {
  if [[ ! -f $D600/.world_done ]]; then
    mkdir -p "$D600/train"
    for scene in "$D"/train/train_s0_*; do
      ln -sfn "$(realpath --relative-to="$D600/train" "$scene")" "$D600/train/$(basename "$scene")"
    done
    timed world_600 z3d world generate --out "$D600" --scenes 400 --start-index 200 --views 24 --res 112 \
      --seed 0 --split train --workers 2
    timed mine_600 z3d data mine --root "$D600"
    touch "$D600/.world_done"
  fi
}
step_features_1to1_600() {
  [[ -f $C/toy_1to1_train_600/index.json ]] && { echo "skip cache 1to1 train 600 (finished)"; return; }
  timed features_1to1_train_600 z3d features --backbone "$BB" --data "$D600" --split train --setting 1to1 \
    --out "$C/toy_1to1_train_600" ${BF16:+--bf16} --batch-size 16
}
step_z3d_residual600_s1() { residual_s1 residual600_s1 "$D600" "$C/toy_1to1_train_600"; }
step_z3d_residual600_s2() { warp_s2 residual600_s2 residual600_s1 "${RESIDUAL[@]}"; }
# The 400-step arm's EMA (0.99) for the 1500 steps: is the longer run worse for its EMA?
step_z3d_residual600_s1_ema99() {
  residual_s1 residual600_s1_ema99 "$D600" "$C/toy_1to1_train_600" --set train.ema_decay=0.99
}
step_z3d_residual_s2() { warp_s2 residual_s2 residual_s1 "${RESIDUAL[@]}"; }
# The shipped Z3D: z3d_warp_s1 (3000 rays_warp steps), then 600 stage-2 steps from the 1600-sample
# 2->4 cache with the decoded-depth loss at weight 10.
warp_s2() { # NAME INIT [--set ...]: the shipped stage-2 recipe (rays_warp, decoded-depth loss 10) from stage-1 run INIT
  local name=$1 init=$2
  shift 2
  train "$R/$name" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" \
    --features "$C/toy_2to4_train_1600" --init "$R/$init/model" --out "$R/$name" --threads 1 \
    --set train.seed=0 --set train.steps=600 --set train.ckpt_every=100 \
    --set model.dit.camera_conditioning=rays_warp --set depth_loss_weight=10.0 "$@"
}
step_z3d_warp_s2() { warp_s2 warp_s2_dl10 warp_s1; }

# Follow-ups (docs/models.md): DD at the shipped Z3D's budget (3000 + 600 steps, the comparison
# T3 asks for), and Z3D's stage 1 continued with the decoded-depth loss (1000 steps from warp_s1).
step_dd_s1_long() {
  train "$R/dd_s1_long" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_s1_long" --threads 1 --steps 3000 \
    --set train.ckpt_every=100
}
step_dd_s2_long() {
  train "$R/dd_s2_long" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" --init "$R/dd_s1_long/model" \
    --out "$R/dd_s2_long" --threads 1 --steps 600 --set train.ckpt_every=100
}
step_z3d_warp_dl10_s1() {
  train "$R/warp_dl10_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train" --init "$R/warp_s1/model" --out "$R/warp_dl10_s1" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=1 --set train.steps=1000 \
    --set train.val_every=500 --set train.ckpt_every=100 --set model.dit.camera_conditioning=rays_warp \
    --set depth_loss_weight=10.0
}
step_z3d_warp_dl10_s2() { warp_s2 warp_dl10_s2 warp_dl10_s1; }

# Validation rooms (docs/models.md#choosing-on-validation-rooms): 20 rooms made as the test split is
# (the in-domain furniture) with another seed, in DV (default data/toy112_val, beside D); the
# arms below are chosen on them, the test and ood splits only score the choice.
DV=${DV:-data/toy112_val}
step_world_val() {
  if [[ ! -f $DV/.world_done ]]; then
    mkdir -p "$DV"
    timed world_val z3d world generate --out "$DV" --scenes 20 --views 24 --res 112 --seed 3000 --split test --workers 1
    timed mine_val z3d data mine --root "$DV"
    touch "$DV/.world_done"
  fi
}
# Against over-fitting, the shipped stage 1 (abl_warp_residual_dl10) and three variants of it at
# 400 steps or fewer: half the steps, half the learning rate, and 600 rooms seen once each (a
# 6400-sample cache of random 1->1 sequences of D600: 400 steps x 16 are one epoch of it).
step_features_1to1_600_6400() {
  [[ -f $C/toy_1to1_train_600_6400/index.json ]] && { echo "skip cache 1to1 600 6400 (finished)"; return; }
  timed features_1to1_600_6400 z3d features --backbone "$BB" --data "$D600" --split train --setting 1to1 \
    --length 6400 --out "$C/toy_1to1_train_600_6400" ${BF16:+--bf16} --batch-size 16
}
step_z3d_regularisation() {
  abl_warp s1_steps200 --set depth_loss_weight=10.0 --set train.steps=200 --set train.val_every=100 "${RESIDUAL[@]}"
  abl_warp s1_lr1e4 --set depth_loss_weight=10.0 --set train.optim.lr=1e-4 "${RESIDUAL[@]}"
  train "$R/s1_rooms600" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D600" \
    --features "$C/toy_1to1_train_600_6400" --out "$R/s1_rooms600" --threads 1 \
    --set data.val_features="$C/toy_1to1_test" --set train.seed=0 --set train.steps=400 \
    --set train.val_every=200 --set train.ckpt_every=100 --set train.ema_decay=0.99 \
    --set model.dit.camera_conditioning=rays_warp --set depth_loss_weight=10.0 "${RESIDUAL[@]}"
}
# DD with Z3D's non-Z3D-specific camera conditioning (rays + the reprojected source depth), the
# shipped DD's steps (2000 + 600).
step_dd_rays_s1() {
  train "$R/dd_rays_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_rays_s1" --threads 1 --steps 2000 \
    --set model.dit.camera_conditioning=rays_prior --set train.ckpt_every=100
}
step_dd_rays_s2() {
  train "$R/dd_rays_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" --init "$R/dd_rays_s1/model" \
    --out "$R/dd_rays_s2" --threads 1 --steps 600 --set model.dit.camera_conditioning=rays_prior --set train.ckpt_every=100
}

# DD with the rays, the prior and a 3x3 convolution over its output's patch grid (the per-patch
# linear output decodes every depth patch on its own): the same budget as dd_rays_s1 / s2.
step_dd_conv_s1() {
  train "$R/dd_conv_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_conv_s1" --threads 1 --steps 2000 \
    --set model.dit.camera_conditioning=rays_prior --set model.dit.output_conv=true --set train.ckpt_every=100
}
step_dd_conv_s2() {
  train "$R/dd_conv_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" --init "$R/dd_conv_s1/model" \
    --out "$R/dd_conv_s2" --threads 1 --steps 600 --set model.dit.camera_conditioning=rays_prior \
    --set model.dit.output_conv=true --set train.ckpt_every=100
}

# DD handed the rendered view too (the non-Z3D-specific part of rays_render: the 3DFM's depth of the
# target rendered from the sources, a depth patch, never a 3DFM token), predicting the clean patches as
# a correction of it, with the rays, the prior and the output convolution: dd_conv's budget.
DD_RENDER=(--set model.dit.camera_conditioning=rays_render --set model.dit.prediction=sample
  --set model.dit.warp_residual=true --set model.dit.output_conv=true --set train.ckpt_every=100)
step_dd_render_s1() {
  train "$R/dd_render_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_render_s1" --threads 1 --steps 2000 \
    "${DD_RENDER[@]}"
}
step_dd_render_s2() {
  train "$R/dd_render_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" --init "$R/dd_render_s1/model" \
    --out "$R/dd_render_s2" --threads 1 --steps 600 "${DD_RENDER[@]}"
}
# Its untrained start (one step at lr 0: the zero-initialised correction returns the rendering's
# 3DFM depth, Render+3DFM's), the reference its training is measured against.
step_dd_render_init() {
  train "$R/dd_render_init" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_render_init" --threads 1 \
    --steps 1 --set train.optim.lr=0.0 "${DD_RENDER[@]}"
}
# The same DD at Z3D's rays_render recipe (400 stage-1 steps, EMA 0.99, then 600 stage-2 steps):
# at 2000 stage-1 steps it ends worse than its untrained start, as Z3D's longer runs did.
step_dd_render400_s1() {
  train "$R/dd_render400_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_render400_s1" --threads 1 \
    --steps 400 --set train.ema_decay=0.99 "${DD_RENDER[@]}"
}
step_dd_render400_s2() {
  train "$R/dd_render400_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" \
    --init "$R/dd_render400_s1/model" --out "$R/dd_render400_s2" --threads 1 --steps 600 "${DD_RENDER[@]}"
}
# The same DD with half its training samples at sigma = 1 for 1200 stage-1 steps (the new Z3D's budget
# and option, not Z3D-specific), then 600 stage-2 steps with the same share.
DD_ONE50=(--set model.flow.train_sigma_one_fraction=0.5)
step_dd_render_one50_1200_s1() {
  train "$R/dd_render_one50_1200_s1" z3d train dd --data "$D" --backbone "$BB" --out "$R/dd_render_one50_1200_s1" \
    --threads 1 --steps 1200 --set train.ema_decay=0.99 "${DD_RENDER[@]}" --set train.ckpt_every=300 "${DD_ONE50[@]}"
}
step_dd_render_one50_1200_s2() {
  train "$R/dd_render_one50_1200_s2" z3d train dd --preset dd_toy_2to4 --data "$D" --backbone "$BB" \
    --init "$R/dd_render_one50_1200_s1/model" --out "$R/dd_render_one50_1200_s2" --threads 1 --steps 600 \
    "${DD_RENDER[@]}" "${DD_ONE50[@]}"
}

# The rendered view (rays_render, docs/models.md): the target views rendered from the sources by
# their 3DFM depth, encoded by the 3DFM, hand the denoiser a token of the target's own view; the
# caches also hold those tokens (--render-tokens), the rest as the plain caches. The shipped
# residual recipe otherwise (400 + 600 steps, lambda = 10, clean tokens as a correction).
step_features_1to1_render() {
  [[ -f $C/toy_1to1_train_render/index.json ]] && { echo "skip cache 1to1 render (finished)"; return; }
  timed features_1to1_render z3d features --backbone "$BB" --data "$D" --split train --setting 1to1 \
    --out "$C/toy_1to1_train_render" --render-tokens ${BF16:+--bf16} --batch-size 16
}
step_features_2to4_1600_render() {
  [[ -f $C/toy_2to4_train_1600_render/index.json ]] && { echo "skip cache 2to4 1600 render (finished)"; return; }
  timed features_2to4_1600_render z3d features --backbone "$BB" --data "$D" --split train --setting 2to4 \
    --length 1600 --out "$C/toy_2to4_train_1600_render" --render-tokens ${BF16:+--bf16} --batch-size 8
}
RENDER=(--set model.dit.camera_conditioning=rays_render --set depth_loss_weight=10.0 "${RESIDUAL[@]}")
step_z3d_render_s1() {
  train "$R/render_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train_render" --out "$R/render_s1" --threads 1 \
    --set train.seed=0 --set train.steps=400 --set train.val_every=0 --set train.ckpt_every=100 \
    --set train.ema_decay=0.99 "${RENDER[@]}"
}
# The same model before any training (one step at lr 0: the zero-initialised correction, so it
# returns the rendered view's token), the reference its training is measured against.
step_z3d_render_init() {
  train "$R/render_init" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train_render" --out "$R/render_init" --threads 1 \
    --set train.seed=0 --set train.steps=1 --set train.val_every=0 --set train.optim.lr=0.0 "${RENDER[@]}"
}
step_z3d_render_s2() {
  train "$R/render_s2" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" \
    --features "$C/toy_2to4_train_1600_render" --init "$R/render_s1/model" --out "$R/render_s2" --threads 1 \
    --set train.seed=0 --set train.steps=600 --set train.ckpt_every=100 "${RENDER[@]}"
}

# The same stage 1 five times as long (2000 steps; every 250th step's checkpoint kept, for the
# learning curve of docs/models.md), the one change against z3d_render_s1.
step_z3d_render2000_s1() {
  train "$R/render2000_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train_render" --out "$R/render2000_s1" --threads 1 \
    --set train.seed=0 --set train.steps=2000 --set train.val_every=0 --set train.ckpt_every=250 \
    --set train.keep_checkpoints=8 --set train.ema_decay=0.99 "${RENDER[@]}"
}
# One change to the shipped stage 1 (the arms of "Five times the stage-1 steps" and "What the
# denoiser fits" in docs/models.md): NAME STEPS CKPT_EVERY [--set ...]; the run is $R/NAME.
render_arm() {
  local name=$1 steps=$2 every=$3
  shift 3
  train "$R/$name" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D" \
    --features "$C/toy_1to1_train_render" --out "$R/$name" --threads "${THREADS:-1}" \
    --set train.seed=0 --set train.steps="$steps" --set train.val_every=0 --set train.ckpt_every="$every" \
    --set train.ema_decay=0.99 "$@" "${RENDER[@]}"
}
render_s2() { # NAME FRACTION [--set ...]: stage 2 of $R/NAME_s1 (600 steps, 2->4), the same share at sigma = 1
  local name=$1 fraction=$2
  shift 2
  train "$R/${name}_s2" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" \
    --features "$C/toy_2to4_train_1600_render" --init "$R/${name}_s1/model" --out "$R/${name}_s2" \
    --threads "${THREADS:-1}" --set train.seed=0 --set train.steps=600 --set train.ckpt_every=100 \
    --set model.flow.train_sigma_one_fraction="$fraction" "$@" "${RENDER[@]}"
}
# 8 DiT blocks instead of 4; the clean-token MSE instead of the velocity MSE (every sigma alike).
step_z3d_render_depth8_s1() { render_arm render_depth8_s1 400 100 --set model.dit.depth=8; }
step_z3d_render_x0_s1() { render_arm render_x0_s1 400 100 --set flow_loss_weighting=x0; }
# Learning rate 1e-3 instead of 2e-4 (the same warm-up and decay).
step_z3d_render_lr1e3_s1() { render_arm render_lr1e3_s1 400 100 --set train.optim.lr=1e-3; }
# The training sigmas' logit-normal centred at 1 instead of 0.
step_z3d_render_lm1_s1() { render_arm render_lm1_s1 400 100 --set model.flow.logit_mean=1.0; }
# A share of the training samples at sigma = 1 (the conditional mean): half, all; for 1200 steps,
# every 300th step's checkpoint kept.
step_z3d_render_one50_s1() { render_arm render_one50_s1 400 100 --set model.flow.train_sigma_one_fraction=0.5; }
step_z3d_render_one100_s1() { render_arm render_one100_s1 400 100 --set model.flow.train_sigma_one_fraction=1.0; }
step_z3d_render_one100_1200_s1() {
  render_arm render_one100_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=1.0
}
step_z3d_render_one50_1200_s1() {
  render_arm render_one50_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=0.5
}
step_z3d_render_one50_s2() { render_s2 render_one50 0.5; }
# Its stage 2 from the 1200-step stage 1 (the same share at sigma = 1).
step_z3d_render_one50_1200_s2() { render_s2 render_one50_1200 0.5; }
# Three quarters of the samples at sigma = 1 for 1200 steps, and its stage 2.
step_z3d_render_one75_1200_s1() {
  render_arm render_one75_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=0.75
}
step_z3d_render_one75_1200_s2() { render_s2 render_one75_1200 0.75; }
# Nine tenths of the samples at sigma = 1 for 1200 steps, and its stage 2.
step_z3d_render_one90_1200_s1() {
  render_arm render_one90_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=0.9
}
step_z3d_render_one90_1200_s2() { render_s2 render_one90_1200 0.9; }
# The 1200-step stage 1 continued for 1200 more steps (a second warm-up and decay, another data
# order), 2400 in all, and its stage 2 (the same share at sigma = 1).
step_z3d_render_one50_c2400_s1() {
  render_arm render_one50_c2400_s1 1200 300 --init "$R/render_one50_1200_s1/model" --set train.seed=1 \
    --set train.keep_checkpoints=4 --set model.flow.train_sigma_one_fraction=0.5
}
step_z3d_render_one50_c2400_s2() { render_s2 render_one50_c2400 0.5; }
# The shipped recipe with the decoded-depth L1 free of a per-view scale (each view's log-depth
# residual less its median), and its stage 2 (the same loss).
step_z3d_render_one50_si_1200_s1() {
  render_arm render_one50_si_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=0.5 --set depth_loss_invariance=scale
}
step_z3d_render_one50_si_1200_s2() { render_s2 render_one50_si_1200 0.5 --set depth_loss_invariance=scale; }
# The same with the L1 free of a per-view scale and shift (the relative error after each view's
# least-squares alignment, as the evaluation aligns), and its stage 2.
step_z3d_render_one50_ssi_1200_s1() {
  render_arm render_one50_ssi_1200_s1 1200 300 --set train.keep_checkpoints=4 \
    --set model.flow.train_sigma_one_fraction=0.5 --set depth_loss_invariance=affine
}
step_z3d_render_one50_ssi_1200_s2() { render_s2 render_one50_ssi_1200 0.5 --set depth_loss_invariance=affine; }
# The regressor on 600 rooms, each of 6400 samples seen once (world_600 first).
step_features_1to1_600_6400_render() {
  [[ -f $C/toy_1to1_train_600_6400_render/index.json ]] && { echo "skip cache 1to1 600 6400 render (finished)"; return; }
  timed features_1to1_600_6400_render z3d features --backbone "$BB" --data "$D600" --split train --setting 1to1 \
    --length 6400 --out "$C/toy_1to1_train_600_6400_render" --render-tokens ${BF16:+--bf16} --batch-size 16
}
step_z3d_render_one100_600_s1() {
  train "$R/render_one100_600_s1" z3d train z3d --config toy --stage 1 --backbone "$BB" --data "$D600" \
    --features "$C/toy_1to1_train_600_6400_render" --out "$R/render_one100_600_s1" --threads "${THREADS:-1}" \
    --set train.seed=0 --set train.steps=400 --set train.val_every=0 --set train.ckpt_every=100 \
    --set train.ema_decay=0.99 --set model.flow.train_sigma_one_fraction=1.0 "${RENDER[@]}"
}
step_z3d_render2000_s2() {
  train "$R/render2000_s2" z3d train z3d --config toy --stage 2 --backbone "$BB" --data "$D" \
    --features "$C/toy_2to4_train_1600_render" --init "$R/render2000_s1/model" --out "$R/render2000_s2" \
    --threads 1 --set train.seed=0 --set train.steps=600 --set train.ckpt_every=100 "${RENDER[@]}"
}

# The error head of the shipped Z3D (Z3D=the pipeline, default this script's three-quarter stage 2;
# the shipped head was fitted on its float16 bundle member, data/bundle_v7/z3d_2to4; DV=the
# validation rooms), fitted on the model's frozen outputs; the examples are cached in the run, so a
# rerun of a begun run reuses them (`z3d train z3d-error` resumes by itself).
step_z3d_error_head() {
  [[ -f $R/error_head_v1/model/config.json ]] && { echo "skip $R/error_head_v1 (finished)"; return; }
  timed error_head_v1 z3d train z3d-error --z3d "${Z3D:-$R/render_one75_1200_s2/model}" --data "$D" \
    --val-data "${DV:-data/toy112_val}" \
    --out "$R/error_head_v1" --threads "${THREADS:-2}"
}

# The depth refiner and the error head on D600's 400 rooms that D lacks (world_600 first), on the
# shipped Z3D's denoiser (its examples are the unrefined conditional mean's, whatever heads the
# model given already has). GATE (default 0.1, the shipped refiner's) is its max_view_gap: it
# corrects only the views whose landed source depth agrees with the decoded one; GATE= (empty)
# fits the ungated refiner, which models.md did not ship, into error_head_v2.
DU=${DU:-data/toy112_unseen}
step_z3d_refine() {
  local gate=${GATE-0.1} name=error_head_v3
  [[ -z $gate ]] && name=error_head_v2
  [[ -f $R/$name/model/config.json ]] && { echo "skip $R/$name (finished)"; return; }
  mkdir -p "$DU/train"
  cp "$D600/ATTRIBUTION.md" "$DU/" 2>/dev/null || true
  for i in $(seq 200 599); do
    scene=$(printf "train_s0_%05d" "$i")
    ln -sfn "$(realpath --relative-to="$DU/train" "$D600/train/$scene")" "$DU/train/$scene"
  done
  timed "$name" z3d train z3d-error --z3d "${Z3D:-toy}" --data "$DU" \
    --val-data "${DV:-data/toy112_val}" --out "$R/$name" --set max_per_scene=2 --set refine=true \
    ${gate:+--set refine_max_view_gap=$gate} \
    --threads "${THREADS:-2}"
}

# LVSM does not use the 3DFM (it renders RGB; the 3DFM reads its output at evaluation).
step_lvsm() {
  train "$R/lvsm" z3d train lvsm --data "$D" --out "$R/lvsm" --threads 1 --steps 2000
}

steps=("$@")
[[ ${#steps[@]} -eq 0 ]] && steps=(features_1to1 z3d_s1 z3d_s2 dd_s1 dd_s2 lvsm)
for s in "${steps[@]}"; do
  declare -F "step_$s" >/dev/null || { echo "train_toy.sh: unknown step '$s'" >&2; exit 2; }
  "step_$s"
done
