"""Register a femur to one radiograph with the shipped model — no initial pose.

    python examples/register_single_view.py [--seed 900001] [--out-dir out/]

Builds a held-out procedural knee (or pass --ct/--labels/--xray for your own data via
`kneereg register`), renders a DRR at a random clinical pose, registers it, prints the
pose and its errors against the truth, and writes an overlay PNG.
"""

import argparse
from pathlib import Path

import numpy as np

import kneereg
from kneereg.metrics import pose_errors
from kneereg.phantom import make_knee
from kneereg.register import Registrar, default_model_path
from kneereg.viz import silhouette_overlay

ap = argparse.ArgumentParser()
ap.add_argument("--seed", type=int, default=900_001, help="phantom patient (held out from training)")
ap.add_argument("--bone", default="femur")
ap.add_argument("--out-dir", default="out")
args = ap.parse_args()

knee = make_knee(args.seed)  # CT (HU), labels, landmarks
reg = Registrar(default_model_path(args.bone))
ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone)  # embed the CT once

projector = kneereg.Projector()  # 128x128, sdd 1000 mm, 1.6 mm pixels
truth = kneereg.sample_training_pose(np.random.default_rng(args.seed), sod=700.0)
image = kneereg.render_drr(ct.bone.volume, truth, projector)  # the "radiograph"

out = reg.register([image], [projector], ct)
print(f"success={out.success} ({out.reason}); timings {', '.join(f'{k}={v:.1f}' for k, v in out.timings_ms.items())}")
if out.success:
    e = pose_errors(ct.points, out.pose, truth)
    print(f"mTRE {e.mtre:.2f} mm (in-plane {e.in_plane:.2f}, depth {e.depth:.2f}), rotation {e.rotation_deg:.2f} deg")
    print(f"1-sigma translation (camera x, y, z): {np.round(out.std_translation_mm, 2)} mm — depth is the weak axis")
    mask = kneereg.render_drr(ct.bone.volume, out.pose, projector) > 0
    true_mask = image > 0
    import cv2

    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    path = Path(args.out_dir) / "single_view_overlay.png"
    cv2.imwrite(str(path), silhouette_overlay(image, mask, true_mask)[..., ::-1])
    print(f"wrote {path} (red: estimate, green: truth)")
