# Femur, denser negatives again (issue 17): train-femur-points.yaml with 16384 points
# per CT and 64 pixels per image (the loss's logits the same size again). At 8192 the
# validation jumped within 200 steps (0.452 -> 0.513) and then stayed (0.503, 0.510):
# this run asks whether twice the density buys another step.
#   kneereg train --config configs/train-femur-points16k.yaml [--resume]
base: train-femur-refine.yaml
out_dir: training/femur-points16k
init: python/kneereg/assets/models/femur.pt
steps: 1000
eval_every: 200
data:
  n_points: 16384
loss:
  pixels_per_image: 64
eval_points: 2048
