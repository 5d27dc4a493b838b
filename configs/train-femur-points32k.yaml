# Femur, denser negatives a third time (issue 17): 32768 points per CT at 32 pixels per
# image (the loss's logits the same size as at 2048 x 512). 2048 -> 8192 -> 16384 points
# gave validation 0.448 -> 0.513 -> 0.548 at step 200: does it go on?
#   kneereg train --config configs/train-femur-points32k.yaml [--resume]
base: train-femur-refine.yaml
out_dir: training/femur-points32k
init: python/kneereg/assets/models/femur.pt
steps: 1000
eval_every: 200
data:
  n_points: 32768
loss:
  pixels_per_image: 32
eval_points: 2048
