# Femur, denser-negatives stage (issue 17): the shipped refiner-stage femur (femur.pt)
# trained on with 8192 points per CT instead of 2048. A pixel's negatives are the
# other sampled points; at 2048 the nearest are several mm from its positives, so the
# loss rarely asks the 2-D side to tell 3-px neighbours apart (the precision the
# accuracy counts); at 4x the density it does. The 3-D encoder and first 2-D U-Net
# stay frozen as in the refiner stage. 128 sampled pixels per image instead of 512
# keep the loss's (B, P, N) logits the size they were (at 512 a step took 10 s, not 4).
# Validation stays at 2048 points per view (eval_points), comparable with the control,
# train-femur-refine-control.yaml.
#   kneereg train --config configs/train-femur-points.yaml [--resume]
base: train-femur-refine.yaml
out_dir: training/femur-points
init: python/kneereg/assets/models/femur.pt
steps: 1000
eval_every: 200
data:
  n_points: 8192
loss:
  pixels_per_image: 128
eval_points: 2048
