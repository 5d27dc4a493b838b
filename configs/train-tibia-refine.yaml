# Tibia, stage 2 (issue 17): the femur's stage-3 recipe (a stacked 2-D refiner on the
# frozen shipped model; docs/training.md) for the tibia, whose 3-D embedding would
# allow 0.80 on held-out LLP26 radiographs where the model reaches 0.33.
#   kneereg train --config configs/train-tibia-refine.yaml [--resume]
base: train-femur-refine.yaml
bone: tibia
out_dir: training/tibia-refine
# Run to step 1600 (2026-12-21) and not shipped: better 3-px accuracy, no better registrations
# (docs/training.md); tibia.pt is still the stage-1 model this stage starts from.
init: python/kneereg/assets/models/tibia.pt
seed: 23
