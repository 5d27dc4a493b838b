# Whole-knee model, refiner stage (issue 20: bone identity): the femur's refiner recipe
# (train-femur-refine.yaml; docs/training.md) on the shipped knee model -- its 3-D
# encoder and first 2-D U-Net frozen, a second 2-D U-Net (width 16, output starting at
# zero) learning a residual of the pixel features. The 3-D embedding (the CT side) is
# unchanged. Cohorts, augmentation: train-knee-real.yaml. Shipped as knee.pt (docs/training.md).
#   kneereg train --config configs/train-knee-refine.yaml [--resume]
# Runs: 1200 steps (shipped), resumed to 2000 (2026-12-21, not shipped), resumed to 3000
# (2026-12-22: --resume steps=3000, the cosine restarting at ~0.3 x its peak). Rule for
# step 3000, set before it was read: it ships if its bone identity on the validation
# knees (data/llp26-ssm-val, 4 knees x 4 poses, bone-only DRRs,
# examples/identity_validation.py) beats the shipped model's by >= 0.2 points; the
# held-out subjects (results/identity.md) are only reported.
base: train-femur-refine.yaml
bone: knee
out_dir: training/knee-refine
# init: the knee model before this stage. knee.pt is now this stage's result; to rerun the
# stage from its start, export training/knee/last.pt (kneereg.train.export_model) and point init there.
init: python/kneereg/assets/models/knee.pt
seed: 29
steps: 1200
eval_every: 200
model:
  grid_size: 64
  grid_spacing: 4.0
