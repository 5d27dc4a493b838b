"""Register a femur to one radiograph with the shipped model — no initial pose.

    python examples/register_single_view.py [--seed 900001] [--out-dir out/]
    python examples/register_single_view.py --radiograph --refine

Builds a held-out procedural knee (or pass --ct/--labels/--xray for your own data via
`kneereg register`), renders a DRR at a random clinical pose, registers it, prints the
pose and its errors against the truth, and writes an overlay PNG. ``--radiograph``
registers a realistic whole-knee radiograph instead (every bone and the soft tissue,
photon noise, detector blur, a display gamma: ``kneereg.capture.realistic_radiograph``);
``--refine`` adds the intensity refinement of the global hypotheses (``kneereg
register --refine``).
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
ap.add_argument("--radiograph", action="store_true", help="a realistic whole-knee radiograph instead of a bone-only DRR")
ap.add_argument("--refine", action="store_true", help="global pose, then intensity refinement (hypotheses and spins)")
args = ap.parse_args()

knee = make_knee(args.seed)  # CT (HU), labels, landmarks
# refine against the bone's contrast over soft tissue, seen through the detector's
# (calibrated) 1 px blur, for a radiograph; its own attenuation for a bone-only DRR
reg = Registrar(default_model_path(args.bone), refine=args.refine, refine_volume="tissue" if args.radiograph else "attenuation",
                refine_options={"psf_px": 1.0} if args.radiograph else None)
ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone)  # embed the CT once

projector = kneereg.Projector()  # 128x128, sdd 1000 mm, 1.6 mm pixels
truth = kneereg.sample_training_pose(np.random.default_rng(args.seed), sod=700.0)
true_mask = kneereg.render_drr(ct.bone.volume, truth, projector) > 0
if args.radiograph:
    from kneereg.capture import realistic_radiograph
    from kneereg.io.ct import hu_to_mu

    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)  # the whole CT, CT frame
    pose_ct = kneereg.Pose.from_matrix(truth.matrix @ ct.bone.ct_to_bone)  # CT frame -> camera
    image = realistic_radiograph(whole, pose_ct, projector, np.random.default_rng(args.seed))
else:
    image = kneereg.render_drr(ct.bone.volume, truth, projector)  # a bone-only DRR

out = reg.register([image], [projector], ct)
print(f"success={out.success} ({out.reason}); timings {', '.join(f'{k}={v:.1f}' for k, v in out.timings_ms.items())}")
if out.success:
    e = pose_errors(ct.points, out.pose, truth)
    print(f"mTRE {e.mtre:.2f} mm (in-plane {e.in_plane:.2f}, depth {e.depth:.2f}), rotation {e.rotation_deg:.2f} deg")
    if out.std_translation_mm is not None:  # (a refined spin hypothesis has no PnP covariance)
        print(f"1-sigma translation of the global solve (camera x, y, z): {np.round(out.std_translation_mm, 2)} mm — depth is the weak axis")
    if out.refinement is not None:
        print(f"refinement: {out.refinement['reason']}")
    for i, h in enumerate(out.hypotheses or []):  # every refined hypothesis; the returned one is marked
        won = np.allclose(h["pose_ct"], out.pose_ct.matrix) if h["pose_ct"] is not None else False
        sim = "n/a" if h["similarity"] is None else f"{h['similarity']:.3f}"
        print(f"  hypothesis {i}: spin {h['spin_deg']:+.0f} deg, similarity {sim}{'  <- returned' if won else ''}")
    mask = kneereg.render_drr(ct.bone.volume, out.pose, projector) > 0
    import cv2

    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    path = Path(args.out_dir) / "single_view_overlay.png"
    cv2.imwrite(str(path), silhouette_overlay(image, mask, true_mask)[..., ::-1])
    print(f"wrote {path} (red: estimate, green: truth)")
