# Femur, sharper-temperature stage (issue 17): the shipped refiner-stage femur
# (femur.pt) trained on with InfoNCE at tau 0.035 instead of 0.07. The embedding is
# flat -- points 3 px apart have features within cos ~0.99 (docs/training.md) -- so at
# tau 0.07 a 3-px neighbour's logit differs from the positive's by a fraction of a nat
# and the loss barely tells them apart; a lower tau weighs those nearest negatives
# more. The 3-D encoder and first 2-D U-Net stay frozen as in the refiner stage. Its
# control is train-femur-refine-control.yaml (same init, data stream and schedule).
#   kneereg train --config configs/train-femur-tau.yaml [--resume]
base: train-femur-refine.yaml
out_dir: training/femur-tau
init: python/kneereg/assets/models/femur.pt
steps: 1000
eval_every: 200
loss:
  tau: 0.035
