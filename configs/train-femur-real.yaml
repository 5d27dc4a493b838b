# Real-anatomy femur model (issue 17): the shipped procedural femur model fine-tuned on
# real bone shapes -- the 20 LLP26 training subjects (both sides, warped and scaled),
# new shapes from a shape model of those 20 only, and procedural knees -- rendered as
# whole-knee radiographs (every bone, soft tissue, detector augmentation).
# Build the cohorts once (deterministic from their seeds, ~8 s per knee):
#   kneereg synth --source llp26-train --patients 40 --seed 11 --out data/llp26-train
#   kneereg synth --source llp26-ssm   --patients 40 --seed 12 --out data/llp26-ssm
#   kneereg synth --patients 20 --seed 13 --held-out 0 --out data/procedural
#   kneereg synth --source llp26-ssm   --patients 4  --seed 14 --out data/llp26-ssm-val
# then  kneereg train --config configs/train-femur-real.yaml [--resume]
# Stage 2 (2026-12-20): steps 1200 -> 2400, resumed from training/femur/last.pt (step
# 1200): the cosine schedule over the new total restarts the lr at ~0.55 x its peak
# and decays it again to the end (set first to 3000, cut to 2400 at step 1350 to fit
# the session; the lr then stepped from 0.61 to 0.45 x peak).
# LLP26 subjects 4, 9, 14, 19, 22, 25 are in none of these (evaluation only).
# One 3-D pass serves views_per_volume views of a CT: 2 CTs x 8 views per step.
bone: femur
out_dir: training/femur
init: python/kneereg/assets/models/femur.pt
steps: 2400
batch_size: 16
seed: 21
log_every: 10
eval_every: 250
eval_views: 8
ckpt_every: 50
keep_checkpoints: 1
threads: 1
model:
  feature_dim: 16
  width3d: 8
  depth3d: 3
  width2d: 8
  depth2d: 4
  norm: group
  normalize: true
  grid_size: 48
  grid_spacing: 3.0
data:
  source: cohort
  cohort_dir: [data/llp26-train, data/llp26-ssm, data/procedural, data/llp26-ssm-val]
  patients: 104          # 40 + 40 + 20 training, the last 4 (shape-model samples of another seed) for validation
  val_patients: 4
  n_points: 2048
  image_size: 128
  pixel_spacing: 1.6
  render: full           # whole-knee radiographs
  views_per_volume: 8
  num_workers: 1
  augment:
    p_background: 0.0
    p_poisson: 0.5
    p_blur: 0.5
    p_gamma: 0.5
    p_noise: 0.3
    p_offset: 0.3
optim:
  lr: 1.0e-3
  warmup_steps: 50
loss:
  tau: 0.07
  pixels_per_image: 512
  fg_weight: 0.5
