# Control for train-femur-tau.yaml (and the oracle-term trial): the same run at tau 0.07 (the
# refiner stage's own recipe, warm-restarted from femur.pt).
#   kneereg train --config configs/train-femur-refine-control.yaml [--resume]
base: train-femur-tau.yaml
out_dir: training/femur-refine-control
loss:
  oracle_weight: 0.0
  tau: 0.07
