"""Sequences: tracking from the previous frame vs init-free registration of every frame.

    python benchmarks/track.py [--bone tibia|femur] [--frames 60] [--views 2] [--every 20] [--retry-every 30] [--orbit-deg 0] [--subject 4] [--threads 1]

A held-out LLP26 knee (never trained on) flexes 0 -> 90 deg in ``--frames`` frames (the
tibia and fibula turned about the femur's flexion axis, the patella by 2/3;
:mod:`kneereg.phantom.articulate`), imaged through the realistic detector (photon noise,
1 px blur, gamma 0.6) in one or two views (the second turned 90 deg about the femur's
long axis; ``--orbit-deg`` also turns the whole leg that far about the femur's long axis
over the sequence). The soft tissue stays with the femur in these images
(:func:`kneereg.phantom.articulate.render_posture`), while the registrar's tissue context
moves with the registered bone: for the tibia at large flexion the simulation, not only
the registration, is off. ``--bone`` is registered in one process, same registrar
(its shipped model, ``psf_px=1``), same frames:

* kneereg tracking (:func:`kneereg.track.track`): frame 0 init-free, then each frame
  refined from the previous one's pose; of the frames in a row that do not verify,
  every ``--retry-every``-th also gets the init-free search;
* init-free on every ``--every``-th frame (global solve + refinement, the peer here:
  what a user without tracking runs per frame).

Prints seconds per frame of each, their ratio, mTRE per frame against the truth and the
verified share; writes ``benchmarks/results/track_<bone>.md`` with the load average measured at
the start and the end of the run.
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
    p.add_argument("--bone", default="tibia", choices=["tibia", "femur", "patella"])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--orbit-deg", type=float, default=0.0, help="the whole leg turned this far about the femur's long axis over the sequence")
    p.add_argument("--views", type=int, default=2, choices=[1, 2])
    p.add_argument("--every", type=int, default=20, help="init-free registration of every n-th frame (the comparison; 0: none)")
    p.add_argument("--retry-every", type=int, default=30, help="tracking: the init-free search on every n-th unverified frame in a row")
    p.add_argument("--subject", type=int, default=4, help="held-out LLP26 subject")
    p.add_argument("--max-flexion", type=float, default=90.0)
    p.add_argument("--first-level", type=int, default=None, help="tracked frames refine from this pyramid level (default TrackOptions')")
    p.add_argument("--others-every", type=int, default=None, help="tracked frames place the other bones on every n-th frame (default TrackOptions')")
    p.add_argument("--no-reuse-gamma", action="store_true", help="tracked frames estimate the display map again (the pre-Seed behaviour, with --first-level 0)")
    p.add_argument("--no-predict", action="store_true", help="tracked frames start from the last pose, not the constant-velocity prediction")
    p.add_argument("--hold-tissue", action=argparse.BooleanOptionalAction, default=None,
                   help="tracked frames hold the soft tissue at the seed's pose while the bone is refined (default TrackOptions')")
    p.add_argument("--jacobian", choices=["analytic", "central"], default="analytic",
                   help="tracked frames: analytic (TrackOptions' default refine_options) or central (refined as an init-free registration)")
    p.add_argument("--start-truth", action="store_true", help="frame 0 tracked from its true pose (no init-free search: profiles the tracked frames alone)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--md", default=None, help="default benchmarks/results/track_<bone>.md")
    a = p.parse_args(argv)
    for k in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ[k] = str(a.threads)
    import numpy as np

    from kneereg.geometry import Pose, Projector
    from kneereg.io.ct import CT
    from kneereg.metrics import pose_errors
    from kneereg.phantom.articulate import flexing_sequence
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee
    from kneereg.register import Registrar, default_model_path
    from kneereg.track import TrackOptions, track

    if a.subject not in LLP26_HELD_OUT:
        raise SystemExit(f"--subject {a.subject}: expected a held-out LLP26 subject {LLP26_HELD_OUT}")
    load0 = os.getloadavg()
    knee = make_llp26_knee(a.subject, spacing=1.0, seed=a.subject)
    ct = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=f"llp26-{a.subject}")
    proj = Projector()
    sim = flexing_sequence(ct, a.frames, a.views, a.max_flexion, a.orbit_deg, proj)
    side, degs, cams = sim.side, sim.flexion_deg, sim.cameras
    rel = [cams[1] @ np.linalg.inv(cams[0])] if a.views == 2 else None
    seq = [(imgs, [proj] * a.views) for imgs in sim.images]
    truths = [sim.truth(i, a.bone) for i in range(a.frames)]  # world -> first camera
    reg = Registrar(default_model_path(a.bone), refine=True, threads=a.threads, refine_options={"psf_px": 1.0})
    t = time.perf_counter()
    prepared = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, a.bone)
    prep_s = time.perf_counter() - t
    to_prepared = ct.bone_to_world @ prepared.bone.bone_to_ct()  # prepared frame -> world

    def mtre(out, i: int) -> float:
        if out.pose is None:
            return float("inf")
        return pose_errors(prepared.points, out.pose, Pose.from_matrix(truths[i] @ to_prepared)).mtre

    topts = TrackOptions(retry_every=a.retry_every, reuse_display_gamma=not a.no_reuse_gamma, predict=not a.no_predict,
                         **({} if a.hold_tissue is None else {"hold_tissue": a.hold_tissue}),
                         **({} if a.first_level is None else {"first_level": a.first_level}),
                         **({} if a.others_every is None else {"others_every": a.others_every}),
                         **({"refine_options": {}} if a.jacobian == "central" else {}))
    tracked = []
    t = time.perf_counter()
    start = Pose.from_matrix(truths[0] @ to_prepared) if a.start_truth else None
    for i, (mode, out, ms) in enumerate(track(reg, prepared, seq, rel, topts, start=start)):
        tracked.append((mode, out.success, mtre(out, i), ms))
        print(f"frame {i:3d} flex {degs[i]:5.1f} deg: {mode:8s} {'verified' if out.success else 'NOT verified':12s} mTRE {tracked[-1][2]:7.2f} mm  {ms / 1e3:6.1f} s", flush=True)
    track_s = (time.perf_counter() - t) / a.frames
    free = []
    for i in range(0, a.frames, a.every) if a.every else ():
        t = time.perf_counter()
        out = reg.register(*seq[i], prepared, view_poses=rel)
        free.append((i, out.success, mtre(out, i), time.perf_counter() - t))
        print(f"init-free frame {i:3d}: {'verified' if out.success else 'NOT verified':12s} mTRE {free[-1][2]:7.2f} mm  {free[-1][3]:6.1f} s", flush=True)
    free_s = float(np.median([f[3] for f in free])) if free else float("nan")
    err = np.array([x[2] for x in tracked])
    ok = np.array([x[1] for x in tracked])
    tracked_ms = [x[3] for x in tracked if x[0] == "tracked"]
    load1 = os.getloadavg()
    how = dict(topts.refine_options) or "the registrar's options (central Jacobian, three damped steps)"
    lines = [
        "# Sequences: tracking vs init-free registration per frame (`benchmarks/track.py`)", "",
        f"Held-out LLP26 subject {a.subject} ({side} knee), the {a.bone}, {a.frames} frames flexing 0-{a.max_flexion:.0f} deg "
        f"({a.max_flexion / max(a.frames - 1, 1):.1f} deg per frame), the leg turned 0-{a.orbit_deg:.0f} deg about the femur's long axis, "
        f"{a.views} view(s), realistic radiographs (soft tissue with the femur); shipped {a.bone} model; "
        f"tracking searches on every {a.retry_every}th unverified frame in a row, tracked frames refine from level {topts.first_level} and place the other bones on every {topts.others_every}th frame "
        f"{'reusing' if topts.reuse_display_gamma else 'estimating again'} the display map, "
        f"{'from the constant-velocity prediction once two frames in a row verified' if topts.predict else 'from the last pose (no prediction)'}, "
        f"{'the soft tissue held at the seed pose' if topts.hold_tissue else 'the soft tissue moving with the bone'}, tracked frames refined with {how}; {a.threads} thread(s); {platform.processor() or platform.machine()}, Python {sys.version.split()[0]}; "
        f"load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end (2 cores).", "",
        f"CT prepared once: {prep_s:.1f} s.", "",
        "| method | s / frame | frames / s | frames within 1 mm | verified | median mTRE (mm) |", "|---|---|---|---|---|---|",
        f"| kneereg tracking (every frame) | {track_s:.2f} | {1 / track_s:.2f} | {np.mean(err < 1):.0%} | {ok.mean():.0%} | {np.median(err):.2f} |",
        f"| init-free per frame (every {a.every}th, {len(free)} frames) | {free_s:.2f} | {1 / free_s:.2f} | {np.mean([f[2] < 1 for f in free]):.0%} | "
        f"{np.mean([f[1] for f in free]):.0%} | {np.median([f[2] for f in free]):.2f} |", "",
        f"Tracking is **{free_s / track_s:.1f}x** the init-free frame rate; median s per tracked frame "
        f"{np.median(tracked_ms) / 1e3 if tracked_ms else float('nan'):.2f}. Modes: "
        + ", ".join(f"{m} {sum(x[0] == m for x in tracked)}" for m in ("search", "tracked", "skipped")) + ".", "",
        "| frame | flexion (deg) | mode | verified | mTRE (mm) | s |", "|---|---|---|---|---|---|",
    ]
    lines += [f"| {i} | {degs[i]:.1f} | {m} | {'yes' if s else 'no'} | {e:.2f} | {ms / 1e3:.1f} |" for i, (m, s, e, ms) in enumerate(tracked)]
    text = "\n".join(lines) + "\n"
    md = Path(a.md or HERE / "results" / f"track_{a.bone}.md")
    md.parent.mkdir(parents=True, exist_ok=True)
    md.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
