# Real-anatomy fibula model (issues 17, 19): the shipped tibia model's weights fine-tuned on
# real bone shapes -- the 20 LLP26 training subjects (both sides, warped and scaled),
# new shapes from a shape model of those 20 only, and procedural knees -- rendered as
# whole-knee radiographs (every bone, soft tissue, detector augmentation).
# (the tibia network already knows the lower leg's image statistics; only the label differs).
# Build the cohorts once (deterministic from their seeds, ~6 s per knee):
#   kneereg synth --source llp26-train --patients 40 --seed 11 --out data/llp26-train
#   kneereg synth --source llp26-ssm   --patients 40 --seed 12 --out data/llp26-ssm
#   kneereg synth --patients 20 --seed 13 --held-out 0 --out data/procedural
#   kneereg synth --source llp26-ssm   --patients 4  --seed 14 --out data/llp26-ssm-val
# then  kneereg train --config configs/train-fibula-real.yaml [--resume]
# LLP26 subjects 4, 9, 14, 19, 22, 25 are in none of these (evaluation only).
# One 3-D pass serves views_per_volume views of a CT: 2 CTs x 8 views per step.
# Cohorts, augmentation, optimisation: as train-femur-real.yaml (the base).
base: train-femur-real.yaml
bone: fibula
out_dir: training/fibula
# (were tibia.pt to gain a 2-D refiner stage, init would drop it, leaving exactly the
# stage-1 tibia this fibula started from)
init: python/kneereg/assets/models/tibia.pt
steps: 1500
seed: 25
