# Femur, bone-only views mixed in (issue 17): every earlier femur stage trained on
# whole-knee radiographs only (render: full), and its held-out accuracy on bone-only
# DRRs stayed ~0.1 below the whole-knee one (step 2600 of train-femur-points32k.yaml:
# LLP26 bone-only / whole knee / realistic 0.496 / 0.603 / 0.597) and flat since step
# 200 -- a domain gap, not capacity. Here 30% of the training views are the bone's own
# line integral (data.p_bone_only, from the same traversal; validation stays whole-knee,
# so eval.csv compares with the earlier stages'). Starts from that step-2600 checkpoint.
#   kneereg train --config configs/train-femur-mixed.yaml [--resume]
base: train-femur-points32k.yaml
out_dir: training/femur-mixed
init: training/femur-points32k/last.pt
steps: 1000
eval_every: 200
data:
  p_bone_only: 0.3
optim:
  lr: 1.0e-3
