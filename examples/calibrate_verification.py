"""Calibrate and check the registration verification (kneereg.verify).

    python examples/calibrate_verification.py collect --set calibration --out results/verification/calibration.csv
    python examples/calibrate_verification.py collect --set evaluation  --out results/verification/evaluation.csv
    python examples/calibrate_verification.py fit     --csv results/verification/calibration.csv
    python examples/calibrate_verification.py report  --csv results/verification/evaluation.csv

Knees. *calibration*: fresh procedural seeds (700000+) and new shapes from the
training-only LLP26 shape model (seeds 15000000+) -- neither training nor evaluation
knees. *evaluation*: the held-out LLP26 subjects (4, 9, 14, 19, 22, 25) and other
fresh procedural seeds (710000+). For each knee and pose: a bone-only DRR and a
realistic radiograph (whole knee, photon noise, blur, display gamma), one view and
two (the second turned 90 deg), each registered globally and with refinement, as
``kneereg register`` does. In the radiographs the knee is flexed away from the CT's
posture by a random 0..``--max-flexion`` deg (tibia and fibula about the femur's
flexion axis, the patella by 2/3; the soft tissue stays with the femur), the normal
case in kinematics; plus per knee a radiograph of noise and the knee's image
registered with another knee's CT (wrong patient) and with its own CT mirrored (the
other side's femur: both views, both image kinds), which must come out failed.
``collect`` writes one CSV row per registration (features, errors, raw SDs; ``--shard
I/N`` collects every N-th knee from the I-th, the rows a full collection gives for them,
so N processes share the cores and ``fit``/``report`` take their CSVs together); ``fit``
writes ``python/kneereg/assets/verification/<bone>.json``; ``report`` writes
``results/reliability.md`` and ``results/reliability.png``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

import kneereg
import kneereg.phantom
from kneereg.calibrate import REFINED, choose_fit_on, fit_calibration, read_rows, reliability, reliability_figure, reliability_markdown
from kneereg.capture import degrade
from kneereg.geometry import rotation_matrix
from kneereg.io.ct import CT
from kneereg.phantom.articulate import FlexedKnee
from kneereg.metrics import pose_errors
from kneereg.models.model import CorrespondenceModel
from kneereg.register import CALIBRATED_SCHEDULE, Registrar, default_model_path
from kneereg.verify import CALIBRATION_DIR, FEATURES, SIDE_KEYS, Calibration, setting_of, side_refused

SETS = {
    # 700003-700007 and 15000004-15000011 joined on 2026-12-21 (20 knees, was 7; --resume adds them to a bone's rows)
    "calibration": {"procedural": list(range(700000, 700008)), "ssm": list(range(15000000, 15000012)), "llp26": []},
    "evaluation": {"procedural": [710000, 710001, 710002], "ssm": [], "llp26": [4, 9, 14, 19, 22, 25]},
}


def knees(name: str, spacing: float):
    """(id, knee) of a set, built on demand."""
    spec = SETS[name]
    for seed in spec["procedural"]:
        yield f"procedural-{seed}", kneereg.phantom.make_knee(seed, spacing=spacing)
    if spec["ssm"] or spec["llp26"]:
        from kneereg.phantom.llp26 import make_llp26_knee, subject_split
        from kneereg.phantom.llp26_ssm import sample_training_shape

        for seed in spec["ssm"]:
            shape, _ = sample_training_shape(seed)
            yield f"ssm-{seed}", make_llp26_knee(shape, spacing=spacing, seed=seed, side=("left", "right")[seed % 2])
        for s in spec["llp26"]:
            assert subject_split(s) == "held_out"
            yield f"llp26-{s}", make_llp26_knee(s, spacing=spacing, seed=s)


def row_of(out, truth: kneereg.Pose, ct, meta: dict) -> dict:
    r = dict(meta)
    r.update(success_raw=bool(out.success), reason=out.reason, has_pose=out.pose is not None and out.verification is not None,
             second_look="second_look_ms" in out.timings_ms, p_success=out.p_success,
             time_ms=out.timings_ms.get("total_ms", float("nan")))
    if out.pose is None or out.verification is None:
        r.update(mtre=float("inf"), **{f: float("nan") for f in FEATURES})
        for c in ("x", "y", "z", "rot"):
            r[f"err_{c}"] = r[f"sd_{c}"] = float("nan")
        return r
    e = pose_errors(ct.points, out.pose, truth)
    dt = out.pose.t - truth.t  # the prepared frame's origin is the bone centroid
    r.update(mtre=e.mtre, in_plane=e.in_plane, depth=e.depth, err_x=dt[0], err_y=dt[1], err_z=dt[2], err_rot=e.rotation_deg)
    sd_t = out.std_translation_mm if out.std_translation_mm is not None else [float("nan")] * 3
    sd_r = float(np.linalg.norm(out.std_rotation_deg)) if out.std_rotation_deg is not None else float("nan")
    r.update(sd_x=sd_t[0], sd_y=sd_t[1], sd_z=sd_t[2], sd_rot=sd_r)
    r.update({f: out.verification[f] for f in FEATURES})
    r.update({k: out.verification[k] for k in SIDE_KEYS if k in out.verification})  # --check-side
    return r


def collect(args: argparse.Namespace) -> None:
    model = CorrespondenceModel.load(args.model or default_model_path(args.bone))
    # --as-shipped: the shipped calibration decides, as in `kneereg register` (and the second
    # look at repeated view solves runs on what it refuses); rows then say what it decided
    common = dict(verification="auto" if args.as_shipped else None, threads=args.threads, check_side=args.check_side)
    schedule = _schedule_of(args)  # the refined registrars' calibrated settings (CALIBRATED_SCHEDULE): rows record them
    regs = {
        ("drr", False): Registrar(model, refine=False, refine_volume="attenuation", **common),
        ("drr", True): Registrar(model, refine=True, refine_volume="attenuation", refine_options={"jacobian": args.jacobian}, **schedule, **common),
        ("radiograph", False): Registrar(model, refine=False, **common),
        ("radiograph", True): Registrar(model, refine=True, refine_volume="tissue", refine_options={"psf_px": 1.0, "jacobian": args.jacobian}, **schedule, **common),
    }
    wanted = set(args.settings or ())

    def runs(refined: bool, views: int) -> bool:
        return not wanted or setting_of(refined, views) in wanted
    proj = kneereg.Projector()
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = read_rows(str(out_path)) if args.resume and out_path.exists() else []
    was = _rows_schedule(rows, str(out_path)) if rows else schedule
    if was != schedule:
        raise SystemExit(f"--resume: {out_path}'s rows were registered with {was}, not {schedule}")
    done = {r["knee"] for r in rows}
    prev = None
    t0 = time.perf_counter()
    full = 0  # rows a full collection has written before this knee: the knee's random streams start from it
    shard, shards = args.shard
    for i, (kid, knee) in enumerate(knees(args.set, args.spacing)):
        base, full = full, full + 8 * args.poses + 10 + (2 if prev is not None else 0)
        if kid in done or i % shards != shard:  # in the file already (--resume), or another shard's
            prev = knee
            continue
        rng = np.random.default_rng([args.seed, base])
        cts = {k: reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, args.bone) for k, reg in regs.items()}
        ct0 = cts[("drr", False)]
        ct_obj = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=kid)
        posed = FlexedKnee(ct_obj, args.bone, ct_obj.bone_to_world @ ct0.bone.bone_to_ct())
        for k in range(args.poses):
            truth = kneereg.sample_training_pose(rng, sod=700.0)
            flexion = float(rng.uniform(0.0, args.max_flexion))
            poses = [truth, kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)]
            rel = [(poses[1] @ truth.inverse()).matrix]
            imgs = {
                "drr": [kneereg.render_drr(ct0.bone.volume, p, proj) for p in poses],
                "radiograph": [degrade(posed.lines(p, flexion, proj), np.random.default_rng([args.seed, k, j])) for j, p in enumerate(poses)],
            }
            for (kind, refined), reg in regs.items():
                for views in (1, 2):
                    if not runs(refined, views):
                        continue
                    out = reg.register(imgs[kind][:views], [proj] * views, cts[(kind, refined)], view_poses=rel[: views - 1] or None)
                    rows.append(row_of(out, truth, cts[(kind, refined)], dict(knee=kid, pose=k, image=kind, views=views, case="normal", setting=setting_of(refined, views),
                                                                             flexion_deg=flexion if kind == "radiograph" else 0.0)))
                    print(f"{kid:18s} pose {k} {kind:10s} {views}v {'refined' if refined else 'global '} mTRE {rows[-1]['mtre']:8.2f}  ({out.reason[:60]}; {time.perf_counter() - t0:.0f} s)", flush=True)
        # failures by construction: the knee's CT mirrored (the other side's femur) for its
        # images; noise; another knee's CT for this knee's image (one view)
        mirrored = {k: reg.prepare_arrays(knee.hu[::-1].copy(), knee.labels[::-1].copy(), knee.spacing, knee.origin, args.bone) for k, reg in regs.items()}
        for (kind, refined), reg in regs.items():
            for views in (1, 2):
                if not runs(refined, views):
                    continue
                out = reg.register(imgs[kind][:views], [proj] * views, mirrored[(kind, refined)], view_poses=rel[: views - 1] or None)
                r = row_of(out, truth, mirrored[(kind, refined)], dict(knee=kid, pose=-1, image=kind, views=views, case="mirrored", setting=setting_of(refined, views)))
                r["mtre"] = float("inf")  # the other side's bone is never the right answer
                rows.append(r)
        noise = np.random.default_rng([args.seed, 99, base + 8 * args.poses + 8]).random(proj.shape).astype(np.float32)
        for (kind, refined), reg in regs.items():
            if kind != "radiograph" or not runs(refined, 1):
                continue
            out = reg.register([noise], [proj], cts[(kind, refined)])
            r = row_of(out, truth, cts[(kind, refined)], dict(knee=kid, pose=-1, image="noise", views=1, case="noise", setting=setting_of(refined, 1)))
            r["mtre"] = float("inf")  # an image of noise holds no bone
            rows.append(r)
            if prev is not None:
                other = reg.prepare_arrays(prev.hu, prev.labels, prev.spacing, prev.origin, args.bone)
                out = reg.register(imgs[kind][:1], [proj], other)
                r = row_of(out, truth, cts[(kind, refined)], dict(knee=kid, pose=-1, image=kind, views=1, case="wrong_patient", setting=setting_of(refined, 1)))
                r["mtre"] = float("inf")  # no pose of another patient's bone is right
                rows.append(r)
        prev = knee
        for r in rows:  # how the refined registrations were made: fit records it in the calibration
            for name, v in schedule.items():
                r.setdefault(name, COLUMNS[name][0](v))
        _write(out_path, rows)
    print(f"wrote {len(rows)} rows to {out_path} in {time.perf_counter() - t0:.0f} s")


# a calibrated schedule setting's CSV cell: (write, read); "" is off, as in rows from before its column
COLUMNS: dict[str, tuple[Callable[[Any], str], Callable[[str], Any]]] = {
    "merge_mm": (lambda v: "" if v is None else str(v), lambda c: None if c in ("", "None", "nan") else float(c)),
    "others_flexion_deg": (lambda v: " ".join(f"{d:g}" for d in v), lambda c: tuple(float(d) for d in c.split())),
}
assert set(COLUMNS) == set(CALIBRATED_SCHEDULE)


def _schedule_of(args: argparse.Namespace) -> dict[str, Any]:
    """The calibrated schedule settings of the refined registrars, from the arguments."""
    return {"merge_mm": args.merge_mm, "others_flexion_deg": tuple(args.others_flexion_deg or ())}


def _rows_schedule(rows: list[dict], what: str) -> dict[str, Any]:
    """The calibrated schedule settings the rows were registered with (their columns;
    off for rows collected before a column existed); several values are an error."""
    out = {}
    for name, (_, read) in COLUMNS.items():
        values = {str(r.get(name, "")) for r in rows}
        if len(values) > 1:
            raise SystemExit(f"{what}: rows registered with different {name} ({sorted(values)}): fit them apart")
        out[name] = read(values.pop() if values else "")
    return out


def _write(path: Path, rows: list[dict]) -> None:
    keys = sorted({k for r in rows for k in r})
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def fit(args: argparse.Namespace) -> None:
    rows = read_rows(args.csv)
    if args.side_checked:
        if not any(r.get("side_ok") not in (None, "") for r in rows):
            raise SystemExit(f"--side-checked: no side check in {args.csv} (collect them with --check-side)")
        rows = [r for r in rows if not side_refused(r)]  # what the side check refuses is refused before the score
    model_path = args.model or default_model_path(args.bone)
    reg = Registrar(CorrespondenceModel.load(model_path), verification=None)
    fit_on = {"all": None, "refined": REFINED}.get(args.fit_on)
    oof = None
    if args.fit_on == "auto":
        fit_on, oof = choose_fit_on(rows, args.precision)
        print("leave one knee out, refined registrations accepted (right, wrong): "
              + ", ".join(f"fitted on {k} rows {v}" for k, v in oof.items()) + f" -> fit on {'refined' if fit_on else 'all'} rows")
    meta = {"model_id": reg.model_id, "bone": args.bone, "model": str(Path(model_path).name), "rows": " ".join(args.csv)}
    if args.side_checked:
        meta["side_checked"] = True
    sched = _rows_schedule(rows, " ".join(args.csv))
    merge = sched["merge_mm"]
    if merge is not None and args.merge_mm is not None and merge != args.merge_mm:
        raise SystemExit(f"--merge-mm {args.merge_mm}: the rows were registered with merge_mm={merge}")
    sched["merge_mm"] = args.merge_mm if merge is None else merge  # rows from before the column: as given
    # the registrar then registers as the rows' registrations did (CALIBRATED_SCHEDULE)
    meta.update({name: (list(v) if isinstance(v, tuple) else float(v)) for name, v in sched.items() if v not in (None, ())})
    if oof is not None:
        meta["fit_on_out_of_fold"] = {k: {"right": v[0], "wrong": v[1]} for k, v in oof.items()}
    cal = fit_calibration(rows, precision=args.precision, meta=meta, fit_on=fit_on)
    out = Path(args.calibration or CALIBRATION_DIR / f"{args.bone}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(cal.to_dict(), indent=1) + "\n")
    print(f"wrote {out}: threshold {cal.threshold:.3f}, {cal.meta['n_right']}/{cal.meta['n_rows']} right")
    rel = reliability(rows, cal)
    print(reliability_markdown(rel, f"calibration set ({' '.join(args.csv)}, fitted on it)"))


def accuracy_table(rows: list[dict]) -> str:
    """Table 1 columns per knee group, image kind, views and stage (normal cases only)."""
    lines = ["| knees | image | views | stage | n | median mTRE (mm) | SR (<5 mm) | median in-plane (mm) | median depth (mm) | median time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    normal = [r for r in rows if r["case"] == "normal"]
    keys = sorted({(r["knee"].split("-")[0], r["image"], int(r["views"]), r["setting"].split("-")[0]) for r in normal})
    for group, image, views, stage in keys:
        sel = [r for r in normal if r["knee"].startswith(group + "-") and r["image"] == image and int(r["views"]) == views and r["setting"].startswith(stage)]
        m = np.array([float(r["mtre"]) for r in sel])
        ip = [float(r["in_plane"]) for r in sel if r.get("in_plane") not in (None, "")]
        dp = [float(r["depth"]) for r in sel if r.get("depth") not in (None, "")]
        t = [float(r["time_ms"]) / 1e3 for r in sel]
        lines.append(f"| {group} | {image} | {views} | {stage} | {len(sel)} | {np.median(m):.2f} | {np.mean(m < 5):.0%} | "
                     f"{np.median(ip) if ip else float('nan'):.2f} | {np.median(dp) if dp else float('nan'):.1f} | {np.median(t):.1f} |")
    return "\n".join(lines) + "\n"


def report(args: argparse.Namespace) -> None:
    rows = read_rows(args.csv)
    cal = Calibration.load(args.calibration or CALIBRATION_DIR / f"{args.bone}.json")
    rel = reliability(rows, cal, args.min_p)
    parts = {}
    for name, pick in (("bone-only DRRs", lambda r: r["image"] == "drr"), ("realistic radiographs", lambda r: r["image"] == "radiograph"),
                       ("made to fail (noise, another patient's CT)", lambda r: r["case"] != "normal")):
        sub = [r for r in rows if pick(r)]
        if sub:
            parts[name] = reliability(sub, cal, args.min_p)
    md = [f"## Verification reliability: {' '.join(args.csv)}", "", f"threshold p >= {cal.threshold if args.min_p is None else args.min_p:.3f}; "
          f"calibration {cal.meta.get('rows')} ({cal.meta.get('n_rows')} registrations"
          f"{' of ' + ', '.join(cal.meta['fitted_on']) if cal.meta.get('fitted_on') else ''}); model {cal.meta.get('model')} ({cal.meta.get('model_id')})", ""]
    md.append(reliability_markdown(rel, "all registrations"))
    for name, r in parts.items():
        md.append(reliability_markdown(r, name))
    md.append("### Registration accuracy of the same registrations (pose scored whatever the verdict)\n")
    md.append(accuracy_table(rows))
    text = "\n".join(md)
    Path(args.md).write_text(text)
    reliability_figure(rel, rows, cal, args.png)
    print(text)
    print(f"wrote {args.md}, {args.png}")


def _shard(text: str) -> tuple[int, int]:
    """``I/N`` as ``(I, N)``, with 0 <= I < N."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N (e.g. 0/2), got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected 0 <= I < N, got {text!r}")
    return i, n


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--set", choices=sorted(SETS), required=True)
    c.add_argument("--out", required=True)
    c.add_argument("--poses", type=int, default=2)
    c.add_argument("--spacing", type=float, default=2.0)
    c.add_argument("--seed", type=int, default=5)
    c.add_argument("--threads", type=int, default=None, help="CPU threads per registration (default: all)")
    c.add_argument("--max-flexion", type=float, default=90.0, help="radiographs: knee flexed 0..this many deg away from the CT's posture")
    c.add_argument("--resume", action="store_true", help="keep the knees already in --out and collect the rest")
    c.add_argument("--settings", nargs="+", default=None, help="collect only these settings (e.g. refined-2)")
    c.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N", help="collect every N-th knee from the I-th (0-based), e.g. 0/2 and 1/2 in two processes")
    c.add_argument("--check-side", action="store_true",
                   help="register with the side check (Registrar(check_side=True)): rows gain side_ok, side_similarity, mirror_similarity; fit them with fit --side-checked")
    c.add_argument("--merge-mm", type=float, default=None, metavar="MM",
                   help="the refined registrars' merge_mm (ScheduleOptions: finish one hypothesis per group the coarse screen brought within MM)")
    c.add_argument("--others-flexion-deg", type=float, nargs="*", default=None, metavar="DEG",
                   help="the refined registrars' others_flexion_deg (ScheduleOptions: the other bones also start at the CT's posture flexed by these angles)")
    c.add_argument("--jacobian", choices=["central", "analytic"], default="central",
                   help="the refined registrations' Jacobian (refine_pose's jacobian; central: the registrar's default)")
    c.add_argument("--as-shipped", action="store_true",
                   help="register with the shipped calibration as `kneereg register` does (success_raw is then its verdict; for checking it, not for fitting)")
    for p in (c, f := sub.add_parser("fit"), r := sub.add_parser("report")):
        p.add_argument("--bone", default="femur")
        p.add_argument("--model", default=None)
        p.add_argument("--calibration", default=None)
    f.add_argument("--csv", nargs="+", required=True, help="collected rows (several files: read together)")
    f.add_argument("--precision", type=float, default=0.99)
    f.add_argument("--merge-mm", type=float, default=None, metavar="MM",
                   help="the rows' merge_mm when they do not record it (collected before the column): recorded in the calibration, which registrars then follow")
    f.add_argument("--side-checked", action="store_true",
                   help="rows collected with --check-side: fit on those that pass it; the calibration then verifies only side-checked registrations")
    f.add_argument("--fit-on", choices=("auto", "all", "refined"), default="auto",
                   help="rows the logistic model is fitted on; auto: refined-only where leave-one-knee-out says so (kneereg.calibrate.choose_fit_on)")
    r.add_argument("--csv", nargs="+", required=True, help="collected rows (several files: read together)")
    r.add_argument("--min-p", type=float, default=None)
    r.add_argument("--md", default="results/reliability.md")
    r.add_argument("--png", default="results/reliability.png")
    args = ap.parse_args()
    {"collect": collect, "fit": fit, "report": report}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
