"""A small held-out cohort through the paper's protocol -> the Table 1 layout.

    python examples/evaluate.py [--patients 2] [--poses 3]

Same as `kneereg evaluate` with a small configuration; writes results/example/.
"""

import argparse

from kneereg.evaluate import EvalConfig, run_evaluation

ap = argparse.ArgumentParser()
ap.add_argument("--patients", type=int, default=2)
ap.add_argument("--poses", type=int, default=3)
args = ap.parse_args()

cfg = EvalConfig(bones=["femur"], unseen_patients=args.patients, seen_patients=0, poses_per_patient=args.poses, out_dir="results/example", figures=False)
print(run_evaluation(cfg)["table"])
