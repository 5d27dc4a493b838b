"""Intensity refinement: kneereg ``refine_pose`` vs DiffDRR's and nanodrr's NCC + Adam, same cases.

    python benchmarks/refine.py [--cases 3] [--delta 10] [--spacing 2.0] [--threads 2] [--peers diffdrr nanodrr]

One process renders the same procedural femur (``make_knee(0)``, bone contrast against
water, :func:`kneereg.refine.bone_contrast`) and registers it from the same starts
(truth perturbed by ``delta`` deg about a random axis and ``delta`` mm in a random
direction) to the clean DRR of the truth (paper detector: 128x128, 1.6 mm, sdd 1000 mm,
sod 700 mm), with

* kneereg: :func:`kneereg.refine.refine_pose` (gradient NCC, coarse to fine LM);
* DiffDRR 0.6.1: :func:`kneereg.baselines.diffdrr_registration.register_diffdrr` (NCC,
  Adam 0.1 rad / 5 mm, Euler ZXY, stop at NCC > 0.999 or 250 steps);
* nanodrr 0.1.7: :func:`kneereg.baselines.nanodrr_registration.register_nanodrr` (its
  ``Registration`` module, the same protocol, 128 samples per ray).

Prints median wall time per registration, the ratio peer / kneereg, the final mTRE and
the share within 1 mm of each, and writes ``benchmarks/results/refine.md``. A third line times kneereg
alone on a realistic whole-knee radiograph of the same truth (``realistic_radiograph``:
all bones, soft tissue, noise, 1 px blur, gamma) with the registrar's refinement
(local gradient NCC, the bone over the CT's soft tissue as the registrar prepares it,
``psf_px=1``; one pass, without the registrar's display-map pass or other bones) from the same
start -- the case the registrar refines for; DiffDRR diverges there (capture study),
so it gets no ratio. Thread counts
(``RAYON_NUM_THREADS``, ``OMP_NUM_THREADS``, torch) are set before anything is imported.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", type=int, default=3)
    p.add_argument("--delta", type=float, default=10.0, help="start offset, deg and mm")
    p.add_argument("--spacing", type=float, default=2.0, help="phantom voxel size, mm")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat-kneereg", type=int, default=3, help="timed repeats of each kneereg run (median)")
    p.add_argument("--peers", nargs="*", default=["diffdrr", "nanodrr"], choices=["diffdrr", "nanodrr"])
    p.add_argument("--out", default=str(HERE / "results" / "refine.md"))
    a = p.parse_args(argv)
    for var in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(a.threads)

    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    import kneereg
    from kneereg.capture import CaptureConfig, _truth, perturb_pose, realistic_radiograph
    from kneereg.io.ct import hu_to_mu
    from kneereg.register import REFINE_DEFAULTS, Registrar, default_model_path
    from kneereg.metrics import pose_errors
    from kneereg.phantom import make_knee
    from kneereg.refine import bone_contrast, refine_pose

    knee = make_knee(0, spacing=a.spacing)
    mu = hu_to_mu(knee.hu)
    bone = bone_contrast(kneereg.Volume(np.where(knee.labels == 1, mu, 0), knee.spacing, knee.origin))
    # the registrar's own "tissue" model: the femur's contrast over the soft tissue of its
    # box + 50 mm (kneereg.data.bone.tissue_context), in the prepared frame
    ct = Registrar(default_model_path("femur"), refine_volume="tissue").prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    prepared_bone, to_prepared = bone_contrast(ct.bone.volume), ct.bone.ct_to_bone
    whole = kneereg.Volume(mu, knee.spacing, knee.origin)
    pts = kneereg.sample_points(bone, 2000, seed=0)
    idx = np.argwhere(bone.data > 0)
    centre = (bone.origin + idx * bone.spacing).T @ bone.data[tuple(idx.T)] / bone.data[tuple(idx.T)].sum()
    proj = kneereg.Projector()
    cfg = CaptureConfig()
    rng = np.random.default_rng(1)
    peers = {}
    if "diffdrr" in a.peers:
        from kneereg.baselines.diffdrr_registration import register_diffdrr

        peers["DiffDRR"] = lambda img, start: register_diffdrr(img, bone, start, proj, centre=centre)
    if "nanodrr" in a.peers:
        from kneereg.baselines.nanodrr_registration import register_nanodrr

        peers["nanodrr"] = lambda img, start: register_nanodrr(img, bone, start, proj)
    rows = []
    for case in range(a.cases):
        truth = _truth(rng, centre, cfg)
        start = perturb_pose(truth, a.delta, centre, rng)
        img = kneereg.render_drr(bone, truth, proj)
        times = []
        for _ in range(a.repeat_kneereg):
            t0 = time.perf_counter()
            kr = refine_pose(img, bone, start, proj)
            times.append(time.perf_counter() - t0)
        radiograph = realistic_radiograph(whole, truth, proj, np.random.default_rng(case))
        rtimes = []
        for _ in range(a.repeat_kneereg):
            t0 = time.perf_counter()
            rr = refine_pose(radiograph, prepared_bone, start.matrix @ np.linalg.inv(to_prepared), proj, context=ct.context, psf_px=1.0, **REFINE_DEFAULTS)
            rtimes.append(time.perf_counter() - t0)
        row = dict(case=case, start=pose_errors(pts, start, truth).mtre, k_time=float(np.median(times)), k_mtre=pose_errors(pts, kr.pose, truth).mtre,
                   k_renders=kr.renders, r_time=float(np.median(rtimes)), r_mtre=pose_errors(pts, kneereg.Pose.from_matrix(rr.pose.matrix @ to_prepared), truth).mtre, r_renders=rr.renders)
        msg = [f"case {case}: start mTRE {row['start']:.1f} mm | kneereg {row['k_time']:.3f} s, mTRE {row['k_mtre']:.3f} mm, {kr.renders} DRRs"]
        for name, run in peers.items():
            t0 = time.perf_counter()
            pr = run(img, start)
            row[name] = dict(time=time.perf_counter() - t0, mtre=pose_errors(pts, pr.pose, truth).mtre, steps=pr.steps)
            msg.append(f"{name} {row[name]['time']:.1f} s ({pr.steps} steps), mTRE {row[name]['mtre']:.3f} mm, ratio {row[name]['time'] / row['k_time']:.0f}x")
        msg.append(f"realistic: kneereg {row['r_time']:.3f} s, mTRE {row['r_mtre']:.3f} mm")
        rows.append(row)
        print(" | ".join(msg), flush=True)
    kt = float(np.median([r["k_time"] for r in rows]))
    within = lambda xs: f"{np.mean(np.asarray(xs) < 1.0):.0%}"
    lines = [
        f"# Refinement: kneereg vs {' and '.join(peers) or 'no peer'} (same cases, same process)",
        "",
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs visible, {a.threads} threads; femur at {a.spacing} mm, "
        f"128x128 px detector, start offset {a.delta:g} deg / {a.delta:g} mm, {a.cases} cases, clean DRR.",
        "",
        "| method | median time (s) | median final mTRE (mm) | within 1 mm | work |",
        "|---|---|---|---|---|",
        f"| kneereg refine_pose | {kt:.3f} | {np.median([r['k_mtre'] for r in rows]):.3f} | {within([r['k_mtre'] for r in rows])} | {np.median([r['k_renders'] for r in rows]):.0f} DRRs |",
    ]
    lines += [f"| {name} NCC + Adam | {np.median([r[name]['time'] for r in rows]):.2f} | {np.median([r[name]['mtre'] for r in rows]):.3f} | "
              f"{within([r[name]['mtre'] for r in rows])} | {np.median([r[name]['steps'] for r in rows]):.0f} steps |" for name in peers]
    lines += [
        f"| kneereg, realistic radiograph (registrar's refinement) | {np.median([r['r_time'] for r in rows]):.3f} | {np.median([r['r_mtre'] for r in rows]):.3f} | "
        f"{within([r['r_mtre'] for r in rows])} | {np.median([r['r_renders'] for r in rows]):.0f} DRRs |",
        "",
    ]
    lines += [f"Speed ratio {name} / kneereg: **{np.median([r[name]['time'] for r in rows]) / kt:.0f}x** (median times)." for name in peers]
    lines.append("")
    text = "\n".join(lines)
    print(text)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
