"""Register a femur to two calibrated radiographs (AP-like + lateral) in one solve.

    python examples/register_two_views.py [--seed 900002]

The second view's pose relative to the first is known (a calibrated C-arm or biplane
setup); one multi-view RANSAC-PnP solve uses both views' matches, which removes most of
the single-view depth error.
"""

import argparse

import numpy as np

import kneereg
from kneereg.geometry import rotation_matrix
from kneereg.metrics import pose_errors
from kneereg.phantom import make_knee
from kneereg.register import Registrar, default_model_path

ap = argparse.ArgumentParser()
ap.add_argument("--seed", type=int, default=900_002)
ap.add_argument("--bone", default="femur")
args = ap.parse_args()

knee = make_knee(args.seed)
reg = Registrar(default_model_path(args.bone))
ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone)
projector = kneereg.Projector()

ap_pose = kneereg.sample_training_pose(np.random.default_rng(args.seed), sod=700.0)
lateral = kneereg.Pose(ap_pose.R @ rotation_matrix([0, 0, np.pi / 2]), ap_pose.t)  # turned 90 deg about the long axis
view_pose = (lateral @ ap_pose.inverse()).matrix  # camera 1 -> camera 2: the calibration
images = kneereg.render_drr(ct.bone.volume, [ap_pose, lateral], projector)

one = reg.register([images[0]], [projector], ct)
two = reg.register(list(images), [projector, projector], ct, view_poses=[view_pose])
for name, out in (("one view", one), ("two views", two)):
    if out.success:
        e = pose_errors(ct.points, out.pose, ap_pose)
        print(f"{name:9s}: mTRE {e.mtre:5.2f} mm (in-plane {e.in_plane:.2f}, depth {e.depth:5.2f}); {out.timings_ms['total_ms']:.0f} ms")
    else:
        print(f"{name:9s}: failed ({out.reason})")
