# Femur, stage 3 (issue 17): more 2-D capacity. A diagnostic showed the 2-D encoder is
# what limits the stage-2 model: with the pixel feature replaced by the mean of its
# positives' 3-D features (the best a 2-D encoder could do against this 3-D embedding),
# accuracy on held-out LLP26 radiographs is 0.81 instead of 0.43 (docs/training.md).
# So the 3-D encoder and the first 2-D U-Net stay fixed (frozen) and a second 2-D U-Net
# (width 16) stacked on the first learns a residual of the pixel features; its output
# starts at zero, so training starts at the stage-2 model. Same cohorts and augmentation
# as train-femur-real.yaml (build them as written there), then
#   kneereg train --config configs/train-femur-refine.yaml [--resume]
bone: femur
out_dir: training/femur-refine
init: python/kneereg/assets/models/femur.pt
freeze: [encoder3d, encoder2d.unet, encoder2d.head, encoder2d.confidence]
steps: 2000
batch_size: 16
seed: 21
log_every: 10
eval_every: 200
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
  refine2d: 16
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
  lr: 1.5e-3
  warmup_steps: 50
loss:
  tau: 0.07
  pixels_per_image: 512
  fg_weight: 0.5
