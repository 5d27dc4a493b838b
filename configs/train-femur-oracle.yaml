# Femur, oracle-feature stage (issue 17): the shipped refiner-stage femur (femur.pt)
# trained on with an added cosine term pulling each pixel's feature toward the
# normalised mean of its positives' 3-D features (losses.oracle_feature_loss). That
# "oracle" feature reaches 0.81 on held-out LLP26 radiographs where the model reaches
# 0.45, and InfoNCE alone leaves the model within cos ~0.88 of it (docs/training.md).
# The 3-D encoder and the first 2-D U-Net stay frozen as in the refiner stage, so the
# oracle is a fixed target. Its control is train-femur-refine-control.yaml (same
# init, data stream and schedule, oracle_weight 0).
#   kneereg train --config configs/train-femur-oracle.yaml [--resume]
base: train-femur-refine.yaml
out_dir: training/femur-oracle
init: python/kneereg/assets/models/femur.pt
steps: 1000
eval_every: 200
loss:
  oracle_weight: 10.0
