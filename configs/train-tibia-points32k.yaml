# Tibia, denser negatives a second time (issue 17): the femur's 32768 points per CT at 32
# pixels per image (configs/train-femur-points32k.yaml: validation 0.513 -> 0.560 at step
# 200 over 8192 points) on the tibia's 8192-point checkpoint (training/tibia-points,
# step 800, validation 0.507). The 3-D encoder and the first 2-D U-Net stay frozen.
#   kneereg train --config configs/train-tibia-points32k.yaml [--resume]
base: train-tibia-refine.yaml
out_dir: training/tibia-points32k
init: training/tibia-points/last.pt
steps: 600
eval_every: 200
eval_points: 2048
data:
  n_points: 32768
loss:
  pixels_per_image: 32
