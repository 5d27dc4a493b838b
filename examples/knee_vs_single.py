"""The whole knee in one call vs four single-bone calls: time and result (issue 19).

    python examples/knee_vs_single.py run [--knees llp26-4 llp26-9 ...] [--views 2] [--out results/knee/vs_single.jsonl]
    python examples/knee_vs_single.py report [--out ...] [--md results/knee_vs_single.md]

The knee study's held-out cases (``examples/knee_registration.py``: realistic radiographs,
the knee flexed U(0, 60) deg away from its CT, the study's first pose of each knee), in
one process, one thread: :class:`kneereg.knee.KneeRegistrar` (every bone, the others
placed beside the verified femur, the joint pass) against what a user without it runs --
``Registrar.prepare_arrays`` + ``register`` once per bone with a model (femur, tibia,
fibula, patella), as ``kneereg register --bone B`` does. Both as shipped, ``psf_px=1``
(the detector blur); model loading is outside both clocks. Each bone's mTRE (world
frame, 3000 of its voxels) and verdict come with the times.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))


def run(a: argparse.Namespace) -> None:
    from knee_registration import as_ct, bone_points, knee_case, knees

    from kneereg.anatomy import anatomical_frames, knee_side
    from kneereg.data.bone import BONES
    from kneereg.geometry import Projector
    from kneereg.knee import KneeRegistrar
    from kneereg.metrics import mean_point_distance_mm
    from kneereg.phantom.articulate import bone_volumes
    from kneereg.register import Registrar, default_model_path, shipped_models

    opts = {"refine_options": {"psf_px": 1.0}, "threads": 1}
    knee_reg = KneeRegistrar(**opts)
    singles = {b: Registrar(default_model_path(b), refine=True, **opts) for b in BONES if b in shipped_models()}
    for b in singles:
        knee_reg.registrar(b)  # load every model before the clocks start
    proj = Projector()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {json.loads(x)["knee"] for x in out.read_text().splitlines() if x.strip()} if out.exists() else set()
    for kid, knee in knees("evaluation"):
        if (a.knees and kid not in a.knees) or kid in done:
            continue
        ct = as_ct(knee, kid)
        side = knee_side(ct.labels, ct.affine, BONES)
        frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
        deg, images, truth, rel = knee_case(ct, frames, bone_volumes(ct, BONES), kid, a.seed, 0, a.views, proj)
        points = {b: bone_points(ct, b) for b in singles}

        def mtre(bone: str, world_to_camera) -> float | None:
            return None if world_to_camera is None else round(mean_point_distance_mm(points[bone], world_to_camera, truth[bone]), 3)

        t = time.perf_counter()
        res = knee_reg.register(ct, images, [proj] * a.views, rel or None, side=side)
        knee_s = time.perf_counter() - t
        row: dict = {"knee": kid, "flexion_offset_deg": deg, "views": a.views, "knee_s": round(knee_s, 2), "knee_bones": {}, "single_bones": {}}
        for b, r in res.bones.items():
            if b in points:
                row["knee_bones"][b] = {"success": r.success, "mtre": mtre(b, r.world_to_camera)}
        for b, reg in singles.items():
            t = time.perf_counter()
            prep = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, b)
            o = reg.register(images, [proj] * a.views, prep, view_poses=rel or None)
            s = time.perf_counter() - t
            row["single_bones"][b] = {"s": round(s, 2), "success": o.success, "mtre": mtre(b, None if o.pose is None else o.pose_world(ct.bone_to_world))}
        row["single_s"] = round(sum(v["s"] for v in row["single_bones"].values()), 2)
        row["load_average"] = os.getloadavg()[0]
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(json.dumps(row), flush=True)


def report(a: argparse.Namespace) -> None:
    rows = [json.loads(x) for x in Path(a.out).read_text().splitlines() if x.strip()]
    if not rows:
        raise SystemExit(f"{a.out}: no rows; run first")
    bones = list(rows[0]["single_bones"])
    md = ["# The whole knee in one call vs four single-bone calls (`examples/knee_vs_single.py`)", "",
          f"{len(rows)} held-out knees of the knee study ({rows[0]['views']} view(s), realistic radiographs, flexed away from the CT), "
          "one process, one thread, models loaded before the clocks; load average at each row's end in the table (2 cores"
          + ("; above 1.2, other jobs shared them and the times are inflated)." if max(r["load_average"] for r in rows) > 1.2 else ", no other job running)."), "",
          "| knee | flex (deg) | knee call (s) | " + " | ".join(f"{b} call (s)" for b in bones) + " | four calls (s) | ratio | load |",
          "|---|---|---|" + "---|" * len(bones) + "---|---|---|"]
    for r in rows:
        md.append(f"| {r['knee']} | {r['flexion_offset_deg']:.0f} | {r['knee_s']:.0f} | " + " | ".join(f"{r['single_bones'][b]['s']:.0f}" for b in bones)
                  + f" | {r['single_s']:.0f} | {r['single_s'] / r['knee_s']:.2f} | {r['load_average']:.1f} |")
    ks, ss = float(np.median([r["knee_s"] for r in rows])), float(np.median([r["single_s"] for r in rows]))
    md += ["", f"Median: knee call **{ks:.0f} s**, four single-bone calls **{ss:.0f} s** (four calls / knee call: "
           f"{np.median([r['single_s'] / r['knee_s'] for r in rows]):.2f}).", "",
           "Verdicts and mTRE (mm) of the same registrations, knee call / single call:", "",
           "| knee | " + " | ".join(bones) + " |", "|---|" + "---|" * len(bones)]

    def cell(v: dict) -> str:
        return "--" if v is None else f"{'ok' if v['success'] else 'unverified'} {v['mtre'] if v['mtre'] is not None else '--'}"

    for r in rows:
        md.append(f"| {r['knee']} | " + " | ".join(f"{cell(r['knee_bones'].get(b))} / {cell(r['single_bones'][b])}" for b in bones) + " |")
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["run", "report"])
    ap.add_argument("--knees", nargs="*", default=None, help="knee ids (default: all held-out knees)")
    ap.add_argument("--views", type=int, default=2, choices=[1, 2])
    ap.add_argument("--seed", type=int, default=190, help="the knee study's seed")
    ap.add_argument("--out", default="results/knee/vs_single.jsonl")
    ap.add_argument("--md", default="results/knee_vs_single.md")
    a = ap.parse_args()
    for k in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(k, "1")
    (run if a.command == "run" else report)(a)


if __name__ == "__main__":
    main()
