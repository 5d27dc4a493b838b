"""The whole knee in one call, on held-out knees flexed away from their CT (issue 19).

    python examples/knee_registration.py run [--views 2] [--out results/knee/cases.jsonl] [--resume]
    python examples/knee_registration.py report [--out ...] [--md results/knee.md]
    python examples/knee_registration.py run --set calibration --femur truth --poses 3 --views 2 --out results/knee/calibration.jsonl
    python examples/knee_registration.py fit-knee --out results/knee/calibration.jsonl
    python examples/knee_registration.py run --set calibration --given femur tibia fibula --poses 3 --views 2 --out results/knee/calibration_patella.jsonl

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

Each run row also holds one verification row per registered bone (features, mTRE,
errors). ``fit-knee`` fits the knee calibrations -- the verification of a bone
registered beside a verified femur -- on the calibration knees of
``examples/calibrate_verification.py`` with the femur given at its true pose
(``KneeRegistrar.register(known=)``); ``report`` checks them on the held-out rows.
``--given femur tibia fibula`` registers the patella alone beside the true other bones:
its knee calibration's rows when only the patella's model changed (the tibia's
registration beside the femur does not use the patella's model).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from kneereg.anatomy import anatomical_frames, knee_side
from kneereg.capture import degrade
from kneereg.data.bone import BONES
from kneereg.geometry import Pose, Projector, rotation_matrix, sample_training_pose
from kneereg.io.ct import CT
from kneereg.joints import joint_angles
from kneereg.knee import JOINTS, KneeOptions, KneeRegistrar
from kneereg.metrics import mean_point_distance_mm
from kneereg.verify import FEATURES, setting_of
from kneereg.phantom.articulate import bone_volumes, flexion_moves, render_posture


def knees(which: str = "evaluation"):
    """(id, knee): the held-out evaluation knees, or the verification calibration knees
    (those of ``examples/calibrate_verification.py``: neither training nor evaluation)."""
    from kneereg.phantom import make_knee
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee

    if which == "calibration":
        sys.path.insert(0, str(Path(__file__).parent))
        from calibrate_verification import knees as calibration_knees

        yield from calibration_knees("calibration", 1.0)
        return
    for i, s in enumerate(LLP26_HELD_OUT):
        yield f"llp26-{s}", make_llp26_knee(s, spacing=1.0, seed=s, side="right" if i % 2 else None)
    for seed in (2040, 2041, 2042, 2043):
        yield f"procedural-{seed}", make_knee(seed, spacing=1.0)


def bone_points(ct: CT, bone: str, n: int = 3000) -> np.ndarray:
    """(<= n, 3) of ``bone``'s voxel centres in CT world mm (a fixed subsample)."""
    pts = np.argwhere(ct.labels == BONES[bone])
    grid = pts[np.random.default_rng(0).choice(len(pts), min(len(pts), n), replace=False)] * ct.spacing + ct.origin
    return grid @ ct.bone_to_world[:3, :3].T + ct.bone_to_world[:3, 3]


def bone_rows(res, points: dict, truth: dict, kid: str, views: int, deg: float, given: set, placed: bool) -> list[dict]:
    """One verification row per registered bone (``kneereg.calibrate`` rows: features,
    mTRE over the bone's ``points``, centroid error in the camera frame, reported SDs),
    so a knee calibration can be fitted on them and checked on others. ``placed``: the
    bones beside the femur were registered with it placed (it was verified or given)."""
    out = []
    for b, r in res.bones.items():
        reg = r.registration
        if r.follows or reg is None or b in given or b not in points:
            continue
        pts = points[b]
        row = {"knee": kid, "bone": b, "views": views, "flexion_deg": deg, "image": "radiograph", "case": "normal", "bone_only": 0.0,
               "setting": setting_of(True, views), "placed": placed and b != "femur",
               "success_raw": bool(reg.success), "reason": reg.reason, "p_success": reg.p_success,
               # which hypothesis won (global / view / start / spin): e.g. how often a flexion start decides
               "chosen_source": next((h.get("source") for h in reg.hypotheses or [] if h["chosen"]), None),
               "second_look": "second_look_ms" in (reg.timings_ms or {}),  # the first answer did not verify
               "has_pose": r.world_to_camera is not None and reg.verification is not None}
        if row["has_pose"]:
            E, T = np.asarray(r.world_to_camera), truth[b]
            row["mtre"] = mean_point_distance_mm(pts, E, T)
            c = np.append(pts.mean(0), 1.0)
            d = (E @ c - T @ c)[:3]
            row.update(err_x=float(d[0]), err_y=float(d[1]), err_z=float(d[2]), err_rot=Pose.from_matrix(E).rotation_error_deg(Pose.from_matrix(T)))
            sd_t = reg.std_translation_mm if reg.std_translation_mm is not None else [float("nan")] * 3
            row.update(sd_x=float(sd_t[0]), sd_y=float(sd_t[1]), sd_z=float(sd_t[2]),
                       sd_rot=float(np.linalg.norm(reg.std_rotation_deg)) if reg.std_rotation_deg is not None else float("nan"))
            row.update({f: float(reg.verification[f]) for f in FEATURES})
        else:
            row["mtre"] = float("inf")
        out.append(row)
    return out


def as_ct(knee, kid: str) -> CT:
    return CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=kid)


def rel_error(est_f: np.ndarray, est_b: np.ndarray, true_f: np.ndarray, true_b: np.ndarray, origin: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and origin translation (mm) error of bone b's pose relative to the femur."""
    e = np.linalg.inv(est_f) @ est_b
    t = np.linalg.inv(true_f) @ true_b
    ang = Pose.from_matrix(t).rotation_error_deg(Pose.from_matrix(e))
    o = np.append(origin, 1.0)
    return ang, float(np.linalg.norm((e @ o - t @ o)[:3]))


def knee_case(ct: CT, frames: dict, vols: dict, kid: str, seed: int, k: int, views: int, proj: Projector):
    """The study's case ``k`` of knee ``kid``: the flexion offset U(0, 60) deg, the
    cameras (the second turned 90 deg about the first's axis, both centred on the
    distal femur), the realistic radiographs, the bones' true world -> first camera
    poses and the views' relative poses. Returns ``(deg, images, truth, rel)``."""
    rng = np.random.default_rng([seed, sum(map(ord, kid))] + ([k] if k else []))
    deg = float(rng.uniform(0, 60))
    T = sample_training_pose(rng, sod=700.0)
    shift = np.eye(4)
    shift[:3, 3] = -frames["femur"][:3, 3]  # the view centred on the joint (the distal femur origin)
    cams = [T.matrix @ shift, Pose(T.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), T.t).matrix @ shift]
    moves = flexion_moves(frames["femur"], deg)
    images = [degrade(render_posture(ct, vols, {b: cam @ m for b, m in moves.items()}, proj), np.random.default_rng([seed, j, sum(map(ord, kid))]))
              for j, cam in enumerate(cams[:views])]
    truth = {b: cams[0] @ m for b, m in moves.items()}
    rel = [cams[1] @ np.linalg.inv(cams[0])][: views - 1]
    return deg, images, truth, rel


def run(a: argparse.Namespace) -> None:
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = set()
    if a.resume and out.exists():
        done = {(r["knee"], r.get("pose", 0), r["views"]) for r in map(json.loads, filter(str.strip, out.read_text().splitlines()))}
    restarts = KneeOptions().joint_pass_restarts_deg if a.joint_restarts is None else dict(a.joint_restarts)
    options = KneeOptions(place_registered=not a.no_place_registered, tissue_with={} if a.no_tissue_with else KneeOptions().tissue_with,
                          joint_pass_restarts_deg=restarts)
    reg = KneeRegistrar(options=options, refine_options={"psf_px": 1.0}, **({"verification": None} if a.set == "calibration" and not a.as_shipped else {}))
    proj = Projector()
    given = set(a.given or ()) | ({"femur"} if a.femur == "truth" else set())
    for kid, knee in knees(a.set):
        todo = [k for k in range(a.poses) if (kid, k, a.views) not in done and not (a.only and kid not in a.only)]
        if not todo:
            continue
        ct = as_ct(knee, kid)
        side = knee_side(ct.labels, ct.affine, BONES)
        frames = anatomical_frames(ct.labels, ct.affine, BONES, side)
        vols = bone_volumes(ct, BONES)
        points = {b: bone_points(ct, b) for b in BONES if b in vols}
        for k in todo:
            deg, images, truth, rel = knee_case(ct, frames, vols, kid, a.seed, k, a.views, proj)
            t0 = time.perf_counter()
            known = {b: truth[b] for b in given}
            res = reg.register(ct, images, [proj] * a.views, rel or None, side=side, known=known)
            sec = time.perf_counter() - t0
            placed = bool(known) or res.bones["femur"].success
            row: dict = {"knee": kid, "pose": k, "side": side, "flexion_offset_deg": deg, "views": a.views, "seconds": sec, "timings_ms": res.timings_ms,
                         "femur_given": "femur" in known, "given": sorted(known), "bone_rows": bone_rows(res, points, truth, kid, a.views, deg, set(known), placed)}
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


KNEE_VOUCHES_FOR = ("refined-2",)
KNEE_VOUCHES_NOTE = ("one view: 5-8 of the 14 one-view calibration registrations per bone were right, too few to vouch "
                     "from, and the held-out knee study saw confident wrong one-view poses (docs/knee.md)")


def _placed_rows(path: str, bone: str) -> list[dict]:
    """The verification rows of ``bone`` registered with the femur placed (the knee path)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    return [b for r in rows for b in r.get("bone_rows", []) if b["bone"] == bone and b.get("placed")]


def fit_knee(a: argparse.Namespace) -> None:
    """Fit each bone's knee calibration (``assets/verification/<bone>-knee.json``) on the
    rows of ``--out`` (the calibration knees, ``run --set calibration --femur truth``)."""
    from kneereg.calibrate import fit_calibration, reliability, reliability_markdown
    from kneereg.register import Registrar, default_model_path
    from kneereg.verify import CALIBRATION_DIR

    for bone in a.bones:
        rows = _placed_rows(a.out, bone)
        path = default_model_path(bone)
        model_id = Registrar(path, verification=None).model_id
        cal = fit_calibration(rows, precision=0.99, meta={"model_id": model_id, "bone": bone, "model": Path(path).name, "rows": a.out,
                                                           "path": "knee: registered with the femur placed (kneereg.knee)",
                                                           "vouches_for": list(KNEE_VOUCHES_FOR), "vouches_note": KNEE_VOUCHES_NOTE})
        dest = CALIBRATION_DIR / f"{bone}-knee.json"
        dest.write_text(json.dumps(cal.to_dict(), indent=1) + "\n")
        print(f"wrote {dest}: threshold {cal.threshold:.3f}, {cal.meta['n_right']}/{cal.meta['n_rows']} right")
        print(reliability_markdown(reliability(rows, cal), f"{bone}: calibration rows (fitted on them)"))


def verification_table(path: str, bones: Sequence[str]) -> str:
    """Precision and recall of ``success`` for the bones registered with the femur placed:
    as the run reported it (the single-bone calibration) and with the shipped knee
    calibration applied to the same rows' features."""
    from kneereg.metrics import SUCCESS_MM
    from kneereg.verify import Calibration, CALIBRATION_DIR

    lines = ["| bone | views | n | within 5 mm | verified (as run) | precision | recall | verified (knee calibration) | precision | recall |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for bone in bones:
        f = CALIBRATION_DIR / f"{bone}-knee.json"
        cal = Calibration.load(f) if f.is_file() else None
        for views in (1, 2):
            rows = [r for r in _placed_rows(path, bone) if r["views"] == views]
            if not rows:
                continue
            right = np.array([r["mtre"] < SUCCESS_MM for r in rows])
            cells = [bone, str(views), str(len(rows)), str(int(right.sum()))]
            verdicts = [np.array([bool(r["success_raw"]) for r in rows])]
            if cal is not None:
                x = np.array([[r.get(k, np.nan) if r["has_pose"] else np.nan for k in FEATURES] for r in rows], dtype=float)
                ok = np.all(np.isfinite(x), axis=1)
                p = np.where(ok, cal.p_success(np.nan_to_num(x)), 0.0)
                verdicts.append(ok & (p >= cal.threshold) & np.array([cal.vouches(r["setting"]) for r in rows], dtype=bool))
            for v in verdicts:
                cells += [str(int(v.sum())), f"{right[v].mean():.0%}" if v.any() else "-", f"{v[right].mean():.0%}" if right.any() else "-"]
            cells += ["-"] * (10 - len(cells))
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def report(a: argparse.Namespace) -> None:
    rows = [json.loads(line) for line in Path(a.out).read_text().splitlines() if line.strip()]
    md = [f"# The whole knee in one call (`examples/knee_registration.py`, {a.out})", "",
          "Realistic radiographs of held-out knees flexed U(0, 60) deg away from their CT; "
          "relative pose of each bone to the femur and Grood & Suntay angle errors. Rows last written "
          f"{time.strftime('%Y-%m-%d', time.gmtime(Path(a.out).stat().st_mtime))}.", ""]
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
    if any(r.get("bone_rows") for r in rows):
        md += ["## Verification of the bones registered beside a verified femur", "", verification_table(a.out, [b for b in a.bones if b != "femur"])]
    text = "\n".join(md) + "\n"
    Path(a.md).write_text(text)
    print(text)


def _bone_angle(text: str) -> tuple[str, float]:
    """``BONE=DEG`` of ``--joint-restarts``."""
    bone, _, deg = text.partition("=")
    try:
        return bone, float(deg)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected BONE=DEG (e.g. patella=1.5), got {text!r}") from None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["run", "report", "fit-knee"])
    ap.add_argument("--views", type=int, default=2, choices=[1, 2])
    ap.add_argument("--seed", type=int, default=190)
    ap.add_argument("--out", default="results/knee/cases.jsonl")
    ap.add_argument("--md", default="results/knee.md")
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-place-registered", action="store_true", help="each bone places the others itself (KneeOptions.place_registered=False)")
    ap.add_argument("--joint-restarts", nargs="*", default=None, metavar="BONE=DEG", type=_bone_angle,
                    help="KneeOptions.joint_pass_restarts_deg (default: the shipped {'patella': 1.5}; none given: off)")
    ap.add_argument("--as-shipped", action="store_true",
                    help="--set calibration: register with the shipped verification (and so the joint pass) instead of none, "
                         "to check on knees that are not the evaluation knees a choice made on them")
    ap.add_argument("--no-tissue-with", action="store_true", help="every bone's soft tissue moves with it (KneeOptions.tissue_with={})")
    ap.add_argument("--set", choices=["evaluation", "calibration"], default="evaluation",
                    help="held-out knees, or the verification calibration knees (registered without a calibration, for fit-knee)")
    ap.add_argument("--poses", type=int, default=1, help="poses per knee")
    ap.add_argument("--bones", nargs="+", default=["tibia", "patella"], help="fit-knee / report: the bones registered beside the femur")
    ap.add_argument("--given", nargs="+", default=None, choices=sorted(BONES), metavar="BONE",
                    help="run: these bones given at their true pose (KneeRegistrar.register(known=)), e.g. femur tibia fibula to register the patella alone beside them")
    ap.add_argument("--femur", choices=["registered", "truth"], default="registered",
                    help="truth: the femur given at its true pose (KneeRegistrar.register(known=)), the other bones registered beside it")
    a = ap.parse_args()
    {"run": run, "report": report, "fit-knee": fit_knee}[a.command](a)


if __name__ == "__main__":
    main()
