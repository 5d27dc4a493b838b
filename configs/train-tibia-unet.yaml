# Tibia, the whole 2-D side trained (issue 17): configs/train-femur-unet.yaml's recipe
# (the first U-Net and the feature head train with the refiner, the 3-D encoder frozen,
# a lower learning rate) on the tibia-mixed checkpoint, whose refiner-only training
# stayed flat (held-out realistic 0.486 -> 0.492).
#   kneereg train --config configs/train-tibia-unet.yaml [--resume]
base: train-tibia-mixed.yaml
out_dir: training/tibia-unet
init: training/tibia-mixed/last.pt
freeze: [encoder3d, encoder2d.confidence]
steps: 2400
eval_every: 200
optim:
  lr: 3.0e-4
