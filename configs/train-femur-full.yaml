# Stage 3 of the shipped femur model: fine-tune the 48^3 model of
# configs/train-femur-fine.yaml on whole-knee radiographs (render: full -- every bone
# and soft tissue in the image, the femur's positives only) with heavier detector
# augmentation, so the femur is found among the other bones of a real radiograph.
#   kneereg train --config configs/train-femur.yaml steps=3000
#   kneereg train --config configs/train-femur-fine.yaml
#   kneereg train --config configs/train-femur-full.yaml
bone: femur
out_dir: runs/femur-full
init: runs/femur-fine/last.pt
steps: 1200
batch_size: 4
seed: 2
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
  render: full           # the whole CT: all bones and soft tissue
  views_per_volume: 2
  num_workers: 1
  augment:
    p_background: 0.0    # real soft tissue is in the render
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
