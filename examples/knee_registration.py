"""The whole knee in one call, on held-out knees flexed away from their CT (issue 19).

    python examples/knee_registration.py run [--views 2] [--out results/knee/cases.jsonl] [--resume]
    python examples/knee_registration.py report [--out ...] [--md results/knee.md]

Knees: the held-out LLP26 subjects 4, 9, 14, 19, 22, 25 (never trained on; every other
one mirrored to a right knee) and fresh procedural seeds 2040-2043. Each radiograph shows
the knee flexed ``U(0, 60)`` deg more than its CT (tibia + fibula turned about the femur's
flexion axis, the patella by 2/3 of that; :mod:`kneereg.phantom.articulate`), at a
training-range pose of the femur, through the realistic detector (photon noise, 1 px
blur, display gamma 0.6; the registrars are told the blur, ``psf_px=1``). Second view:
the first turned 90 deg about the femur's long axis. :class:`kneereg.knee.KneeRegistrar`
registers every bone with a model; errors are those of the tibia's and the patella's pose
relative to the femur (rotation angle; translation of the bone's anatomical origin) and
of the Grood & Suntay angles, against the truth on the same frames.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from kneereg.anatomy import anatomical_frames, knee_side
from kneereg.capture import degrade
from kneereg.data.bone import BONES
from kneereg.geometry import Pose, Projector, rotation_matrix, sample_training_pose
from kneereg.io.ct import CT
from kneereg.joints import joint_angles
from kneereg.knee import JOINTS, KneeOptions, KneeRegistrar
from kneereg.phantom.articulate import bone_volumes, flexion_moves, render_posture


def knees():
    from kneereg.phantom import make_knee
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee

    for i, s in enumerate(LLP26_HELD_OUT):
        yield f"llp26-{s}", make_llp26_knee(s, spacing=1.0, seed=s, side="right" if i % 2 else None)
    for seed in (2040, 2041, 2042, 2043):
        yield f"procedural-{seed}", make_knee(seed, spacing=1.0)


def as_ct(knee, kid: str) -> CT:
    return CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=kid)


def rel_error(est_f: np.ndarray, est_b: np.ndarray, true_f: np.ndarray, true_b: np.ndarray, origin: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and origin translation (mm) error of bone b's pose relative to the femur."""
    e = np.linalg.inv(est_f) @ est_b
    t = np.linalg.inv(true_f) @ true_b
    d = np.linalg.inv(t) @ e
    ang = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
    o = np.append(origin, 1.0)
    return ang, float(np.linalg.norm((e @ o - t @ o)[:3]))


def run(a: argparse.Namespace) -> None:
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if a.resume and out.exists():
        done = {(r["knee"], r["views"]) for r in map(json.loads, filter(str.strip, out.read_text().splitlines()))}
    reg = KneeRegistrar(options=KneeOptions(place_registered=not a.no_place_registered), refine_options={"psf_px": 1.0})
    proj = Projector()
    for kid, knee in knees():
        if (kid, a.views) in done or (a.only and kid not in a.only):
            continue
        rng = np.random.default_rng([a.seed, sum(map(ord, kid))])
        ct = as_ct(knee, kid)
        side = knee_side(ct.labels, ct.affine, BONES)
        frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
        deg = float(rng.uniform(0, 60))
        centre = frames["femur"][:3, 3]  # the view centred on the joint (the distal femur origin)
        T = sample_training_pose(rng, sod=700.0)
        shift = np.eye(4)
        shift[:3, 3] = -centre
        cams = [T.matrix @ shift, Pose(T.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), T.t).matrix @ shift]
        moves = flexion_moves(frames["femur"], deg)
        vols = bone_volumes(ct, BONES)
        images = []
        for j, cam in enumerate(cams[: a.views]):
            truth = {b: cam @ m for b, m in moves.items()}
            images.append(degrade(render_posture(ct, vols, truth, proj), np.random.default_rng([a.seed, j, sum(map(ord, kid))])))
        truth = {b: cams[0] @ m for b, m in moves.items()}
        rel = [cams[1] @ np.linalg.inv(cams[0])][: a.views - 1]
        t0 = time.perf_counter()
        res = reg.register(ct, images, [proj] * a.views, rel or None, side=side)
        sec = time.perf_counter() - t0
        row: dict = {"knee": kid, "side": side, "flexion_offset_deg": deg, "views": a.views, "seconds": sec, "timings_ms": res.timings_ms}
        for b, r in res.bones.items():
            est = r.world_to_camera
            row[f"{b}_success"] = r.success
            row[f"{b}_p"] = None if r.registration is None else r.registration.p_success
            if est is not None:
                o = np.append(frames.get(b, frames["tibia"])[:3, 3] if b in frames else np.argwhere(ct.labels == BONES[b]).mean(0) * ct.spacing + ct.origin, 1.0)
                row[f"{b}_abs_mm"] = float(np.linalg.norm((est @ o - truth[b] @ o)[:3]))
        for j, (pa, pb) in JOINTS.items():
            ra, rb = res.bones.get(pa), res.bones.get(pb)
            if ra is None or rb is None or ra.world_to_camera is None or rb.world_to_camera is None:
                continue
            row[f"{j}_rot_deg"], row[f"{j}_trans_mm"] = rel_error(ra.world_to_camera, rb.world_to_camera, truth[pa], truth[pb], frames[pb][:3, 3])
            ta = joint_angles(truth[pa] @ frames[pa], truth[pb] @ frames[pb], side).as_dict()
            ea = joint_angles(ra.world_to_camera @ frames[pa], rb.world_to_camera @ frames[pb], side).as_dict()
            row[f"{j}_truth"] = ta
            row[f"{j}_error"] = {k: ea[k] - ta[k] for k in ta}
            row[f"{j}_reported"] = res.joints.get(j) is not None
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        print(f"{kid}: flex +{deg:.0f} deg, {sec:.0f} s; " + ", ".join(f"{b} {'ok' if r.success else 'x'} {row.get(f'{b}_abs_mm', float('nan')):.1f} mm" for b, r in res.bones.items())
              + "; " + ", ".join(f"{j} {row.get(f'{j}_rot_deg', float('nan')):.2f} deg / {row.get(f'{j}_trans_mm', float('nan')):.2f} mm" for j in JOINTS), flush=True)


def report(a: argparse.Namespace) -> None:
    rows = [json.loads(line) for line in Path(a.out).read_text().splitlines() if line.strip()]
    md = [f"# The whole knee in one call (`examples/knee_registration.py`, {a.out})", "",
          "Realistic radiographs of held-out knees flexed U(0, 60) deg away from their CT; "
          "relative pose of each bone to the femur and Grood & Suntay angle errors.", ""]
    for views in sorted({r["views"] for r in rows}):
        sub = [r for r in rows if r["views"] == views]
        md += [f"## {views} view(s), {len(sub)} knees", "",
               "| joint | rot. err. median (deg) | trans. err. median (mm) | flexion within 1 deg | valgus within 1 deg | ext. rot. within 2 deg | all three | reported (both bones verified) |",
               "|---|---|---|---|---|---|---|---|"]
        for j in JOINTS:
            have = [r for r in sub if f"{j}_rot_deg" in r]
            if not have:
                continue
            e = [r[f"{j}_error"] for r in have]
            fl = np.mean([abs(x["flexion_deg"]) <= 1 for x in e])
            va = np.mean([abs(x["valgus_deg"]) <= 1 for x in e])
            ex = np.mean([abs(x["external_rotation_deg"]) <= 2 for x in e])
            al = np.mean([abs(x["flexion_deg"]) <= 1 and abs(x["valgus_deg"]) <= 1 and abs(x["external_rotation_deg"]) <= 2 for x in e])
            md.append(f"| {j} | {np.median([r[f'{j}_rot_deg'] for r in have]):.2f} | {np.median([r[f'{j}_trans_mm'] for r in have]):.2f} | "
                      f"{fl:.0%} | {va:.0%} | {ex:.0%} | {al:.0%} | {np.mean([r[f'{j}_reported'] for r in have]):.0%} |")
        md += ["", "| knee | flex offset | s | " + " | ".join(f"{b} (mm, verified)" for b in ("femur", "tibia", "fibula", "patella")) + " |",
               "|---|---|---|---|---|---|---|"]
        for r in sub:
            cells = [f"{r.get(f'{b}_abs_mm', float('nan')):.1f} {'yes' if r.get(f'{b}_success') else 'no'}" if f"{b}_success" in r else "-" for b in ("femur", "tibia", "fibula", "patella")]
            md.append(f"| {r['knee']} | {r['flexion_offset_deg']:.0f} | {r['seconds']:.0f} | " + " | ".join(cells) + " |")
        md.append(f"\nmedian seconds per knee: {np.median([r['seconds'] for r in sub]):.1f}\n")
    text = "\n".join(md) + "\n"
    Path(a.md).write_text(text)
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["run", "report"])
    ap.add_argument("--views", type=int, default=2, choices=[1, 2])
    ap.add_argument("--seed", type=int, default=190)
    ap.add_argument("--out", default="results/knee/cases.jsonl")
    ap.add_argument("--md", default="results/knee.md")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-place-registered", action="store_true", help="each bone places the others itself (KneeOptions.place_registered=False)")
    a = ap.parse_args()
    run(a) if a.command == "run" else report(a)


if __name__ == "__main__":
    main()
