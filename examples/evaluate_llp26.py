"""The shipped femur model on held-out *real* bone shapes (LLP26), global + refinement.

    python examples/evaluate_llp26.py [--subjects 4 9 14] [--poses 4] [--views 1]
    python examples/evaluate_llp26.py --similarity gradncc --no-spins   # the older pipeline

The model was trained on procedural knees only; LLP26 subjects 4, 9, 14, 19, 22, 25 are
held out of every kneereg training split (``kneereg.phantom.llp26.subject_split``).
Each pose is registered twice: from a bone-only DRR and from a realistic whole-knee
radiograph (every bone and the soft tissue, photon noise, detector blur, a display
gamma: ``kneereg.capture.realistic_radiograph``). Prints the per-case mTRE and, per
condition, the median and the success rate (mTRE < 5 mm). Needs ``pip install
".[llp26]"`` (the LLP26 shape model).
"""

import argparse

import numpy as np

import kneereg
from kneereg.capture import realistic_radiograph
from kneereg.geometry import rotation_matrix
from kneereg.io.ct import hu_to_mu
from kneereg.metrics import SUCCESS_MM, pose_errors
from kneereg.models.model import CorrespondenceModel
from kneereg.phantom.llp26 import make_llp26_knee, subject_split
from kneereg.register import SPIN_DEFAULTS, Registrar, default_model_path

ap = argparse.ArgumentParser()
ap.add_argument("--subjects", type=int, nargs="+", default=[4, 9, 14], help="held-out LLP26 subjects")
ap.add_argument("--poses", type=int, default=4, help="random clinical poses per subject")
ap.add_argument("--views", type=int, default=1, choices=[1, 2], help="1: AP-like; 2: + the view turned 90 deg")
ap.add_argument("--similarity", default=None, help="refinement similarity (default: the registrar's)")
ap.add_argument("--no-spins", action="store_true", help="no spin hypotheses about the long axis")
ap.add_argument("--seed", type=int, default=777)
ap.add_argument("--psf-px", type=float, default=1.0, help="detector blur the radiographs' refinement models (default: the simulated detector's, 1 px; 0: none)")
args = ap.parse_args()
for s in args.subjects:
    if subject_split(s) != "held_out":
        raise SystemExit(f"subject {s} is in the training split; held out: 4, 9, 14, 19, 22, 25")

model = CorrespondenceModel.load(default_model_path("femur"))
opts = dict(refine=True, spin_deg=() if args.no_spins else SPIN_DEFAULTS, refine_options=None if args.similarity is None else {"similarity": args.similarity})
# bone-only DRRs are refined against the bone's own attenuation, radiographs against its
# contrast over soft tissue, seen through the detector's (known, calibrated) blur
radio = {**opts, "refine_options": {**(opts["refine_options"] or {}), "psf_px": args.psf_px}}
regs = {"drr": Registrar(model, refine_volume="attenuation", **opts), "radiograph": Registrar(model, refine_volume="tissue", **radio)}
proj = kneereg.Projector()
errors: dict[str, list[float]] = {c: [] for c in regs}
for s in args.subjects:
    knee = make_llp26_knee(s, spacing=2.0)
    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)  # the whole CT, CT frame
    rng = np.random.default_rng(args.seed + s)
    for k in range(args.poses):
        truth = kneereg.sample_training_pose(rng, sod=700.0)  # prepared femur -> camera
        poses = [truth, kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)][: args.views]
        rel = [(p @ truth.inverse()).matrix for p in poses[1:]]
        for cond, reg in regs.items():
            ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
            if cond == "drr":
                images = [kneereg.render_drr(ct.bone.volume, p, proj) for p in poses]
            else:
                images = [realistic_radiograph(whole, kneereg.Pose.from_matrix(p.matrix @ ct.bone.ct_to_bone), proj, np.random.default_rng([s, k, j])) for j, p in enumerate(poses)]
            out = reg.register(images, [proj] * len(images), ct, view_poses=rel or None)
            e = pose_errors(ct.points, out.pose, truth).mtre if out.pose is not None else float("inf")
            errors[cond].append(e)
            print(f"subject {s:2d} pose {k} {cond:10s} mTRE {e:7.2f} mm  ({out.reason}; {out.timings_ms.get('total_ms', 0):.0f} ms)", flush=True)
for cond, e in errors.items():
    a = np.asarray(e)
    print(f"{cond:10s} {args.views} view(s): median mTRE {np.median(a):.2f} mm, SR {np.mean(a < SUCCESS_MM):.0%} (n={len(a)})")
