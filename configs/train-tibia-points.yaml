# Tibia, denser-negatives stage (issue 17): train-femur-points.yaml's recipe (8192
# points per CT, 128 pixels per image, validation at 2048 points) on the tibia's
# refiner-stage checkpoint (training/tibia-refine/last.pt, step 1600, validation
# 0.428). The 3-D encoder and the first 2-D U-Net stay frozen.
#   kneereg train --config configs/train-tibia-points.yaml [--resume]
base: train-tibia-refine.yaml
out_dir: training/tibia-points
init: training/tibia-refine/last.pt
steps: 800
eval_every: 200
eval_points: 2048
data:
  n_points: 8192
loss:
  pixels_per_image: 128
