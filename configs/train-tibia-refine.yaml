# Tibia, stage 2 (issue 17): the femur's stage-3 recipe (a stacked 2-D refiner on the
# frozen shipped model; docs/training.md) for the tibia, whose 3-D embedding would
# allow 0.80 on held-out LLP26 radiographs where the model reaches 0.33.
#   kneereg train --config configs/train-tibia-refine.yaml [--resume]
base: train-femur-refine.yaml
bone: tibia
out_dir: training/tibia-refine
# init: the tibia model before this stage. tibia.pt is now this stage's result (2026-12-21,
# step 1600); to rerun the stage from its start, point init at the stage-1 tibia
# (git show 19e8584:python/kneereg/assets/models/tibia.pt -- the same weights as tibia.pt
# without encoder2d.refiner.*, which this stage froze).
init: python/kneereg/assets/models/tibia.pt
seed: 23
