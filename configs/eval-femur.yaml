# kneereg evaluate --config configs/eval-femur.yaml
# The paper's Table 1 layout on the procedural cohort: femur and patella, seen vs
# unseen patients, one vs two views, held-out poses. Keys: kneereg.evaluate.EvalConfig.
bones: [femur, patella]
unseen_patients: 8          # held-out phantoms (seeds 900000..), never used in training
unseen_first_seed: 900000
seen_patients: 4            # training patients of each model's stored split
poses_per_patient: 10       # held-out poses per patient (sampler of the paper, own seed)
pose_seed: 12345
views: [1, 2]               # single view, and AP-like + the view turned 90 deg
second_view_deg: 90.0
n_points: 4096              # CT points matched against
matching: top1              # or mutual (transmission-aware mutual check)
threshold_px: 3.0           # RANSAC inlier threshold
out_dir: results
