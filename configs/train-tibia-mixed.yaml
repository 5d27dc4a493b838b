# Tibia, bone-only views mixed in (issue 17): the femur's recipe of
# configs/train-femur-mixed.yaml (30% of training views the bone's own line integral,
# data.p_bone_only; validation stays whole-knee) on the tibia's 32768-point checkpoint
# (training/tibia-points32k, step 1000, validation 0.565), whose held-out bone-only
# accuracy trails its whole-knee one as the femur's did.
#   kneereg train --config configs/train-tibia-mixed.yaml [--resume]
base: train-tibia-points32k.yaml
out_dir: training/tibia-mixed
init: training/tibia-points32k/last.pt
steps: 1000
eval_every: 200
data:
  p_bone_only: 0.3
optim:
  lr: 1.0e-3
