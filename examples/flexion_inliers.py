"""How a femur model's matches hold up as the knee flexes: per view, the share of its
matches within 3 px of the true pose (what the verification's ``min_view_inlier_share``
reads), on the tracking benchmark's sequence (:func:`kneereg.phantom.articulate.flexing_sequence`:
held-out LLP26-4, two realistic views, flexing 0-90 deg while the leg turns 0-30 deg).

    python examples/flexion_inliers.py --models python/kneereg/assets/models/femur.pt /tmp/femur_posture.pt [--every 5]

Prints a markdown table, one row per ``--every``-th frame, each model on the same images.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from kneereg.geometry import Pose, Projector
from kneereg.io.ct import CT
from kneereg.metrics import reprojection_errors
from kneereg.phantom.articulate import flexing_sequence
from kneereg.phantom.llp26 import make_llp26_knee
from kneereg.register import Registrar


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", required=True, help="femur model files")
    ap.add_argument("--subject", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--orbit-deg", type=float, default=30.0)
    ap.add_argument("--threshold-px", type=float, default=3.0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    knee = make_llp26_knee(a.subject, spacing=1.0, seed=a.subject)
    ct = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=f"llp26-{a.subject}")
    proj = Projector()
    sim = flexing_sequence(ct, a.frames, 2, 90.0, a.orbit_deg, proj)
    regs = [Registrar(m, refine=False) for m in a.models]
    prepared = [r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "femur") for r in regs]
    print("| frame | flexion (deg) | " + " | ".join(f"{m}: view 1 / view 2" for m in a.models) + " |")
    print("|---|---|" + "---|" * len(a.models))
    for i in range(0, a.frames, a.every):
        cells = []
        for reg, pc in zip(regs, prepared):
            to_prepared = ct.bone_to_world @ pc.bone.bone_to_ct()
            shares = []
            for j, img in enumerate(sim.images[i]):
                m = reg.match(img, proj, pc)
                err = reprojection_errors(m["uv"], m["points"], Pose.from_matrix(sim.truth(i, "femur", j) @ to_prepared), proj)
                shares.append(float(np.mean(err <= a.threshold_px)) if len(err) else 0.0)
            cells.append(" / ".join(f"{s:.0%}" for s in shares))
        print(f"| {i} | {sim.flexion_deg[i]:.0f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
