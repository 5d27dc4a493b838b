# Whole-knee model, refiner stage (issue 20: bone identity): the femur's refiner recipe
# (train-femur-refine.yaml; docs/training.md) on the shipped knee model -- its 3-D
# encoder and first 2-D U-Net frozen, a second 2-D U-Net (width 16, output starting at
# zero) learning a residual of the pixel features. The 3-D embedding (the CT side) is
# unchanged. Cohorts, augmentation: train-knee-real.yaml. Shipped as knee.pt (docs/training.md).
#   kneereg train --config configs/train-knee-refine.yaml [--resume]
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
