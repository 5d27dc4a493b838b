# Real-anatomy patella model (issue 17): the shipped procedural patella model fine-tuned on
# real bone shapes -- the 20 LLP26 training subjects (both sides, warped and scaled),
# new shapes from a shape model of those 20 only, and procedural knees -- rendered as
# whole-knee radiographs (every bone, soft tissue, detector augmentation).
# Build the cohorts once (deterministic from their seeds, ~8 s per knee):
#   kneereg synth --source llp26-train --patients 40 --seed 11 --out data/llp26-train
#   kneereg synth --source llp26-ssm   --patients 40 --seed 12 --out data/llp26-ssm
#   kneereg synth --patients 20 --seed 13 --held-out 0 --out data/procedural
#   kneereg synth --source llp26-ssm   --patients 4  --seed 14 --out data/llp26-ssm-val
# then  kneereg train --config configs/train-patella-real.yaml [--resume]  (same cohorts as the femur)
# Stage 2 (2026-12-23): steps 1000 -> 2000, resumed from training/patella/last.pt (step
# 1000, validation still rising 0.718 -> 0.741 over its last 250 steps): the cosine
# schedule over the new total restarts the lr at ~0.5 x its peak and decays it again.
# LLP26 subjects 4, 9, 14, 19, 22, 25 are in none of these (evaluation only).
# One 3-D pass serves views_per_volume views of a CT: 2 CTs x 8 views per step.
# Cohorts, augmentation, optimisation: as train-femur-real.yaml (the base).
base: train-femur-real.yaml
bone: patella
out_dir: training/patella
init: python/kneereg/assets/models/patella.pt
steps: 2000
seed: 22
model:
  grid_size: 32
  grid_spacing: 1.5
