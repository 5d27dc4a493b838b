# Patella correspondence model (the shipped python/kneereg/assets/models/patella.pt).
# Sized for 2 (shared) CPU cores; scale steps/patients/widths up on a GPU.
#   kneereg train --config configs/train-patella.yaml [--resume] [key=value ...]
bone: patella
out_dir: runs/patella
steps: 1500              # optimizer steps (~20 min on one CPU core)
batch_size: 4            # samples per step (2 bones x 2 views)
seed: 0
log_every: 10
eval_every: 250          # held-out correspondence accuracy (< 3 px) every 250 steps
eval_views: 8            # fixed poses per held-out patient
ckpt_every: 250
threads: 1               # torch CPU threads: 1 beats 2 when another job holds a core (0: torch default)
model:
  feature_dim: 16        # d
  width3d: 8
  depth3d: 3
  width2d: 8
  depth2d: 4
  norm: group
  normalize: true        # cosine similarity / tau
  grid_size: 32          # 32^3 grid ...
  grid_spacing: 1.5      # ... of 1.5 mm = a 48 mm box around the patella centroid
data:
  source: phantom        # procedural knees (seeds first_seed ...), or: cohort + cohort_dir
  patients: 32           # 28 training + 4 held-out patients (split stored in checkpoints)
  val_patients: 4
  first_seed: 1000
  n_points: 2048
  image_size: 128        # 128 x 128 DRRs, 1.6 mm pixels, sdd 1000 mm, sod 700 mm
  pixel_spacing: 1.6
  render: bone           # bone-only DRRs (+ a random soft-tissue background, below)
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
  lr: 3.0e-3
  warmup_steps: 100
loss:
  tau: 0.07
  pixels_per_image: 512
  fg_weight: 0.5
