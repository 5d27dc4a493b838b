"""Why a global (correspondence + RANSAC-PnP) pose is off: the matches or the vote?

    python examples/diagnose_global.py [--bone femur] [--patients 3] [--poses 4]

For held-out procedural knees (the evaluation's unseen seeds and pose stream) and
bone-only DRRs of one view and of two (the second turned 90 deg about the long axis),
each case prints:

* ``acc``: the share of the view's matches within 3 px of where the true pose projects
  their CT points (correspondence accuracy of what RANSAC is given);
* ``mTRE``: the global pose's error;
* ``inl`` / ``truth``: matches within the RANSAC threshold of the returned pose and of
  the true one. More at the returned pose than at the truth means the wrong matches
  agree with each other on a wrong pose (the model's doing: no vote can fix it); fewer
  means RANSAC missed the truth's consensus (the search's doing);
* ``oracle``: the pose PnP finds from the correct matches alone -- the best any vote
  over these matches can reach.

The summary gives the medians and how many failures each cause explains. With the
shipped femur model (the defaults: 3 patients x 4 poses, 2 mm phantoms): one view,
global 18.6-40.7 mm (median 32.5) against an oracle of 17.2-32.9 mm (median 27.1) --
one view's depth is the limit even with correct matches -- and the wrong pose
out-voted the truth in all 12; two views, global 2.6-43.6 mm (median 13.9) against an
oracle of 0.7-3.3 mm (median 1.2), 9 failures, 7 of them out-voted, 2 missed by RANSAC.
"""

import argparse

import numpy as np

import kneereg
from kneereg.evaluate import EvalConfig, _second_view
from kneereg.metrics import pose_errors, reprojection_errors
from kneereg.phantom import make_knee
from kneereg.register import Registrar, default_model_path

ap = argparse.ArgumentParser()
ap.add_argument("--bone", default="femur", help="femur | patella (a shipped model)")
ap.add_argument("--patients", type=int, default=3, help="held-out phantoms (seeds 900000 on)")
ap.add_argument("--poses", type=int, default=4, help="poses per patient")
ap.add_argument("--spacing", type=float, default=2.0, help="phantom voxel size, mm (the evaluation uses 1.0)")
args = ap.parse_args()

cfg = EvalConfig()
reg = Registrar(default_model_path(args.bone))
proj = kneereg.Projector(cfg.sdd, (cfg.pixel_spacing, cfg.pixel_spacing), (cfg.image_size, cfg.image_size))
rng = np.random.default_rng(cfg.pose_seed)
opts = dict(threshold=reg.solve_options.threshold_px, max_iterations=reg.solve_options.ransac_iterations, seed=reg.seed)


def solve(ms: list[dict], rel: list[np.ndarray], keep: list[np.ndarray] | None = None) -> kneereg.Pose | None:
    keep = keep or [np.ones(len(m["uv"]), bool) for m in ms]
    if len(ms) == 1:
        r = kneereg.solve_pnp(ms[0]["uv"][keep[0]], ms[0]["points"][keep[0]], proj.K, weights=ms[0]["weights"][keep[0]], **opts)
    else:
        views = [(m["uv"][k], m["points"][k], proj.K, R) for m, k, R in zip(ms, keep, rel)]
        r = kneereg.solve_pnp_multiview(views, weights=[m["weights"][k] for m, k in zip(ms, keep)], **opts)
    return kneereg.Pose.from_matrix(r.pose) if r.success else None


rows: dict[int, list[tuple[float, float, int, int]]] = {1: [], 2: []}
for seed in range(cfg.unseen_first_seed, cfg.unseen_first_seed + args.patients):
    knee = make_knee(seed, spacing=args.spacing)
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone)
    for k in range(args.poses):
        truth = kneereg.sample_training_pose(rng, sod=cfg.sod)
        second = _second_view(truth, cfg.second_view_deg)
        poses = [truth, second]
        rel = [np.eye(4), (second @ truth.inverse()).matrix]
        ms = [reg.match(im, proj, ct) for im in kneereg.render_drr(ct.bone.volume, poses, proj)]
        correct = [reprojection_errors(m["uv"], m["points"], p, proj) < 3.0 for m, p in zip(ms, poses)]
        line = f"patient {seed} pose {k}: acc {correct[0].mean():.2f} / {correct[1].mean():.2f}"
        for nv in (1, 2):
            found, oracle = solve(ms[:nv], rel[:nv]), solve(ms[:nv], rel[:nv], correct[:nv])
            e = pose_errors(ct.points, found, truth).mtre if found else float("inf")
            eo = pose_errors(ct.points, oracle, truth).mtre if oracle else float("inf")
            n_found = sum(int((reprojection_errors(m["uv"], m["points"], kneereg.Pose.from_matrix(R @ found.matrix), proj) <= reg.solve_options.threshold_px).sum()) for m, R in zip(ms[:nv], rel)) if found else 0
            n_truth = sum(int(c.sum()) for c in correct[:nv])
            rows[nv].append((e, eo, n_found, n_truth))
            line += f" | {nv} view{'s' if nv > 1 else ''}: mTRE {e:6.1f} mm, inl {n_found} truth {n_truth}, oracle {eo:5.1f} mm"
        print(line, flush=True)

for nv, r in rows.items():
    a = np.array(r, dtype=float)
    failed = a[:, 0] >= 5.0
    outvoted = int(np.sum(failed & (a[:, 2] >= a[:, 3])))
    print(f"{nv} view{'s' if nv > 1 else ''}: median mTRE {np.median(a[:, 0]):.1f} mm (oracle {np.median(a[:, 1]):.1f}), "
          f"failures {int(failed.sum())}/{len(a)}: wrong pose out-voted the truth {outvoted}, RANSAC missed it {int(failed.sum()) - outvoted}")
