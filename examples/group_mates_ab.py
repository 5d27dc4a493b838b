"""A/B: the tibia refined with and without its fibula in the DRR (``group_mates``).

    python examples/group_mates_ab.py run [--out results/knee/group_mates.jsonl] [--only KNEE ...]
    python examples/group_mates_ab.py report [--out ...] [--md results/group_mates.md]

The knee study's held-out knees and radiographs (``examples/knee_registration.py``:
flexed U(0, 60) deg away from the CT, realistic detector, two views), the femur placed
at its true pose (the knee path beside a verified femur), the tibia registered from a
start 3 deg and 3 mm off its truth (one global hypothesis, no spins or view
hypotheses) by two registrars that differ only in ``ScheduleOptions.group_mates``:
off, the fibula is water in the tibia's soft-tissue context and is not rendered at
all; on, it moves with the tibia at its CT attenuation. Reports the tibia's rotation
error and mTRE.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def run(a: argparse.Namespace) -> None:
    from knee_registration import as_ct, knee_case, knees

    from kneereg.anatomy import anatomical_frames, knee_side
    from kneereg.data.bone import BONES
    from kneereg.geometry import Pose, Projector, rotation_matrix
    from kneereg.metrics import pose_errors
    from kneereg.phantom.articulate import bone_volumes
    from kneereg.register import Registrar, default_model_path

    regs = {m: Registrar(default_model_path("tibia"), refine=True, hypotheses=1, spin_deg=(), view_hypotheses=False, group_mates=m,
                         refine_options={"psf_px": 1.0}) for m in (False, True)}
    proj = Projector()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for kid, knee in knees("evaluation"):
        if a.only and kid not in a.only:
            continue
        ct = as_ct(knee, kid)
        side = knee_side(ct.labels, ct.affine, BONES)
        frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
        deg, images, truth, rel = knee_case(ct, frames, bone_volumes(ct, BONES), kid, a.seed, 0, 2, proj)  # the knee study's first pose
        femur = Pose.from_matrix(truth["femur"] @ ct.bone_to_world)
        r = np.random.default_rng([7, sum(map(ord, kid))])
        ax = r.normal(size=3)
        ax /= np.linalg.norm(ax)
        row: dict = {"knee": kid, "flex": deg}
        for m, reg in regs.items():
            prep = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "tibia")
            tp = Pose.from_matrix(truth["tibia"] @ ct.bone_to_world @ prep.bone.bone_to_ct())
            start = Pose(rotation_matrix(np.deg2rad(3.0) * ax) @ tp.R, tp.t + 3.0 * ax[[2, 0, 1]])
            t = time.perf_counter()
            res = reg.register(images, [proj] * 2, prep, view_poses=rel, starts=[start], placed={"femur": femur})
            row[str(m).lower()] = {"rot": round(tp.rotation_error_deg(res.pose), 3), "mtre": round(pose_errors(prep.points, res.pose, tp).mtre, 3),
                                   "p": res.p_success, "s": round(time.perf_counter() - t, 1),
                                   "sim": (res.refinement or {}).get("linearized", {}).get("similarity_after")}
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


def report(a: argparse.Namespace) -> None:
    rows = [json.loads(x) for x in Path(a.out).read_text().splitlines() if x.strip()]
    md = ["# The fibula in the tibia's DRR (`examples/group_mates_ab.py`)", "",
          f"{len(rows)} held-out knees of the knee study (two views, realistic, flexed away from the CT), femur at its truth, "
          "tibia refined from 3 deg / 3 mm off. p: the tibia's knee calibration as shipped when this ran (fitted without the fibula).", "",
          "| knee | flex (deg) | rot. err. without fibula (deg) | with (deg) | mTRE without (mm) | with (mm) | similarity without | with |",
          "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, t = r["false"], r["true"]
        md.append(f"| {r['knee']} | {r['flex']:.0f} | {f['rot']:.2f} | {t['rot']:.2f} | {f['mtre']:.2f} | {t['mtre']:.2f} | {f['sim']:.3f} | {t['sim']:.3f} |")
    med = lambda k, m: float(np.median([r[m][k] for r in rows]))  # noqa: E731
    md += ["", f"Median rotation error {med('rot', 'false'):.2f} -> **{med('rot', 'true'):.2f} deg**, mTRE {med('mtre', 'false'):.2f} -> "
           f"**{med('mtre', 'true'):.2f} mm**; rotation error below 1 deg in {sum(r['false']['rot'] < 1 for r in rows)} -> "
           f"{sum(r['true']['rot'] < 1 for r in rows)} of {len(rows)}."]
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["run", "report"])
    ap.add_argument("--out", default="results/knee/group_mates.jsonl")
    ap.add_argument("--md", default="results/group_mates.md")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--seed", type=int, default=190)
    a = ap.parse_args()
    (run if a.command == "run" else report)(a)


if __name__ == "__main__":
    main()
