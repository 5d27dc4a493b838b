# Femur, the whole 2-D side trained (issue 17): every stage since train-femur-refine.yaml
# trained only the stacked refiner (freeze: encoder3d, encoder2d.unet, head, confidence),
# and train-femur-mixed.yaml's validation flattened at ~0.61 by step 800. The oracle
# bound (docs/training.md) says the 3-D embedding allows ~0.8, so the 2-D side is what
# limits: here the first U-Net and the feature head train too (the 3-D encoder stays
# frozen: one forward pass per CT), at a lower learning rate. Starts from the
# femur-mixed step-1600 checkpoint.
#   kneereg train --config configs/train-femur-unet.yaml [--resume]
base: train-femur-mixed.yaml
out_dir: training/femur-unet
init: training/femur-mixed/last.pt
freeze: [encoder3d, encoder2d.confidence]
steps: 2400
eval_every: 200
optim:
  lr: 3.0e-4
