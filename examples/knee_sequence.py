"""The whole knee over a flexion sequence, one init-free ``--bone all`` call per frame.

    python examples/knee_sequence.py [--subject 4] [--frames 8] [--max-flexion 70] [--views 2]
        [--csv results/knee_sequence.csv] [--md results/knee_sequence.md] [--figure docs/knee_sequence.png]

A held-out LLP26 knee (never trained on) flexes 0 -> ``--max-flexion`` deg away from its
CT's posture (:func:`kneereg.phantom.articulate.flexing_sequence`: the tibia and fibula
about the femur's flexion axis, the patella by 2/3), imaged through the realistic
detector in one or two views. Each frame is registered as ``kneereg register --bone all
--refine --psf-px 1`` would (:class:`kneereg.knee.KneeRegistrar`, no tracking, no
initial pose); the rows are the ``--csv`` session table (:func:`kneereg.knee.csv_row`,
rewritten after each frame), the figure ``kneereg angles``' with the true angles beneath
(:func:`kneereg.viz.joint_angle_figure`), and the table the per-frame angle errors.
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", type=int, default=4, help="held-out LLP26 subject")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--max-flexion", type=float, default=70.0)
    ap.add_argument("--views", type=int, default=2, choices=[1, 2])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--csv", type=Path, default=HERE / "results" / "knee_sequence.csv")
    ap.add_argument("--md", type=Path, default=HERE / "results" / "knee_sequence.md")
    ap.add_argument("--figure", type=Path, default=HERE / "docs" / "knee_sequence.png")
    ap.add_argument("--replot", action="store_true", help="no registration: the figure and table again from --csv")
    a = ap.parse_args()
    os.environ["RAYON_NUM_THREADS"] = str(a.threads)

    import cv2
    import numpy as np

    from kneereg.anatomy import anatomical_frames
    from kneereg.data.bone import BONES
    from kneereg.geometry import Projector
    from kneereg.io.atomic import atomic_path
    from kneereg.io.ct import CT
    from kneereg.joints import joint_angles
    from kneereg.knee import ANGLE_FIELDS, CSV_FIELDS, JOINTS, KneeRegistrar, csv_row, read_angles_csv
    from kneereg.phantom.articulate import flexing_sequence
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee
    from kneereg.viz import joint_angle_figure

    if a.subject not in LLP26_HELD_OUT:
        raise SystemExit(f"--subject {a.subject}: expected a held-out LLP26 subject {LLP26_HELD_OUT}")
    knee = make_llp26_knee(a.subject, spacing=1.0, seed=a.subject)
    ct = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=f"llp26-{a.subject}")
    proj = Projector()
    sim = flexing_sequence(ct, a.frames, a.views, a.max_flexion, 0.0, proj)
    frames = anatomical_frames(ct.labels, ct.affine, BONES, sim.side)
    rel = [sim.cameras[1] @ np.linalg.inv(sim.cameras[0])] if a.views == 2 else None
    true = {j: {k: np.array([joint_angles(sim.truth(i, pa) @ frames[pa], sim.truth(i, pb) @ frames[pb], sim.side).as_dict()[k]
                             for i in range(a.frames)]) for k in ANGLE_FIELDS} for j, (pa, pb) in JOINTS.items()}
    if not a.replot:
        reg = KneeRegistrar(refine_options={"psf_px": 1.0}, threads=a.threads)
        rows = []
        for i, imgs in enumerate(sim.images):
            t = time.perf_counter()
            out = reg.register(ct, imgs, [proj] * a.views, rel, side=sim.side)
            rows.append(csv_row(out, [f"frame {i} view {v}" for v in range(a.views)]))
            with atomic_path(a.csv) as tmp, tmp.open("w", newline="") as f:  # a killed run leaves a whole table
                w = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
                w.writeheader()
                w.writerows(rows)
            verdicts = " ".join(f"{b} {'ok' if r.success else 'x'}" for b, r in out.bones.items())
            print(f"frame {i}: flex {sim.flexion_deg[i]:.0f} deg, {time.perf_counter() - t:.0f} s; {verdicts}", flush=True)

    measured = read_angles_csv(a.csv)
    with a.csv.open(newline="") as f:
        secs = [float(r["total_ms"]) / 1e3 for r in csv.DictReader(f)]
    with atomic_path(a.figure) as tmp:
        cv2.imwrite(str(tmp), joint_angle_figure(measured, truth=true)[..., ::-1])
    names = {"flexion_deg": "flexion", "valgus_deg": "valgus", "external_rotation_deg": "ext. rot."}
    lines = [f"# The whole knee over a flexion sequence (`examples/knee_sequence.py`)", "",
             f"Held-out LLP26 subject {a.subject} ({sim.side} knee), {a.frames} frames flexing 0-{a.max_flexion:g} deg away from the CT's posture, "
             f"{a.views} view(s), realistic radiographs; each frame registered init-free by `KneeRegistrar` (`--bone all --refine --psf-px 1`), "
             f"{a.threads} renderer thread(s). Errors: measured - true Grood & Suntay angle (deg); '-' where the joint was not reported "
             f"(a bone not verified). Figure: `{a.figure.relative_to(HERE) if a.figure.is_relative_to(HERE) else a.figure}`; session table: "
             f"`{a.csv.relative_to(HERE) if a.csv.is_relative_to(HERE) else a.csv}`.", "",
             "| frame | flexion (deg) | s | " + " | ".join(f"{ {'tibiofemoral': 'TF', 'patellofemoral': 'PF'}.get(j, j)} {names[k]} err." for j in JOINTS for k in ANGLE_FIELDS) + " |",
             "|---|---|---|" + "---|" * (len(JOINTS) * len(ANGLE_FIELDS))]
    errs = {(j, k): measured[j][k] - true[j][k] for j in JOINTS for k in ANGLE_FIELDS}
    for i in range(a.frames):
        cells = ["-" if not np.isfinite(errs[j, k][i]) else f"{errs[j, k][i]:+.2f}" for j in JOINTS for k in ANGLE_FIELDS]
        lines.append(f"| {i} | {sim.flexion_deg[i]:.0f} | {secs[i]:.0f} | " + " | ".join(cells) + " |")
    lines += [""]
    for j in JOINTS:
        e = np.stack([errs[j, k] for k in ANGLE_FIELDS], 1)
        ok = np.isfinite(e).all(1)
        within = (np.abs(e[ok, 0]) <= 1) & (np.abs(e[ok, 1]) <= 1) & (np.abs(e[ok, 2]) <= 2)
        lines.append(f"{j}: reported in {ok.sum()} of {a.frames} frames; flexion and valgus within 1 deg and rotation within 2 deg in "
                     f"{within.sum()} of those; median |error| " + ", ".join(f"{names[k]} {np.median(np.abs(e[ok, n])):.2f}" if ok.any() else f"{names[k]} -"
                                                                     for n, k in enumerate(ANGLE_FIELDS)) + " deg.")
    lines += ["", f"Median seconds per frame: {np.median(secs):.0f}."]
    with atomic_path(a.md) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
