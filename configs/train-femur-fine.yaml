# Stage 2 of the shipped femur model: fine-tune the 32^3-grid model of
# configs/train-femur.yaml (run to 3000 steps) on a finer 48^3 grid of 3 mm.
# Why: at 4.5 mm the grid is coarser than the 3 px (~3.4 mm at the bone) accuracy
# threshold, which capped held-out correspondence accuracy near 0.33.
#   kneereg train --config configs/train-femur.yaml steps=3000
#   kneereg train --config configs/train-femur-fine.yaml
bone: femur
out_dir: runs/femur-fine
init: runs/femur/last.pt
steps: 2000
batch_size: 4
seed: 1
log_every: 10
eval_every: 500
eval_views: 8
ckpt_every: 250
threads: 1
model:
  feature_dim: 16
  width3d: 8
  depth3d: 3
  width2d: 8
  depth2d: 4
  norm: group
  normalize: true
  grid_size: 48          # 48^3 grid ...
  grid_spacing: 3.0      # ... of 3 mm = the same 144 mm box
data:
  source: phantom
  patients: 32
  val_patients: 4
  first_seed: 1000
  n_points: 2048
  image_size: 128
  pixel_spacing: 1.6
  render: bone
  views_per_volume: 2
  num_workers: 1
  augment:
    p_background: 0.3
    p_poisson: 0.3
    p_blur: 0.3
    p_gamma: 0.3
    p_noise: 0.3
    p_offset: 0.3
optim:
  lr: 2.0e-3
  warmup_steps: 100
loss:
  tau: 0.07
  pixels_per_image: 512
  fg_weight: 0.5
