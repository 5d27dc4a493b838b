# Femur, refiner stage (issue 17; after the two real-shape stages): more 2-D capacity. With each pixel's feature replaced by
# the mean of its positives' 3-D features (the best a 2-D encoder could do against this
# 3-D embedding), the stage-2 femur would reach 0.81 on held-out LLP26 radiographs
# instead of 0.42 (docs/training.md): the 2-D encoder binds. So the 3-D encoder and the
# first 2-D U-Net stay fixed and a second 2-D U-Net (width 16) stacked on the first
# learns a residual of the pixel features; its output starts at zero, so training
# starts at the stage-2 model. Cohorts, augmentation and the rest: train-femur-real.yaml.
#   kneereg train --config configs/train-femur-refine.yaml [--resume]
# Planned for 2000 steps, cut to 1600 at step 250 to fit the session (resumed: the
# cosine then continues from the shorter plan).
# init (from the base): femur.pt, which is now this stage's result; to rerun the stage from
# its start, point init at the stage-2 checkpoint, init=training/femur/last.pt.
base: train-femur-real.yaml
out_dir: training/femur-refine
freeze: [encoder3d, encoder2d.unet, encoder2d.head, encoder2d.confidence]
steps: 1600
eval_every: 200
model:
  refine2d: 16
optim:
  lr: 1.5e-3
