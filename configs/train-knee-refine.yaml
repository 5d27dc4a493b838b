# Whole-knee model, refiner stage (issue 20: bone identity): the femur's refiner recipe
# (train-femur-refine.yaml; docs/training.md) on the shipped knee model -- its 3-D
# encoder and first 2-D U-Net frozen, a second 2-D U-Net (width 16, output starting at
# zero) learning a residual of the pixel features. The 3-D embedding is unchanged, so
# the landmark atlases (tied to it) stay valid. Cohorts, augmentation: train-knee-real.yaml.
#   kneereg train --config configs/train-knee-refine.yaml [--resume]
base: train-femur-refine.yaml
bone: knee
out_dir: training/knee-refine
init: python/kneereg/assets/models/knee.pt
seed: 29
steps: 1200
eval_every: 200
model:
  grid_size: 64
  grid_spacing: 4.0
