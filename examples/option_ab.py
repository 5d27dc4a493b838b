"""A/B of registrar options on held-out knees: same images, same poses, each setting.

    python examples/option_ab.py --set context_voxel_mm=1.5 --set context_voxel_mm=2.0 [--bone femur] [--subjects 4 9 14 19 22 25] [--md results/ab.md]

Each ``--set`` is one setting (``key=value[,key=value]`` of :class:`kneereg.register.Registrar`
options, values parsed as Python literals). Every setting registers the same cases: per
held-out LLP26 subject (never trained on) one training-range pose, a realistic
radiograph (whole knee, photon noise, 1 px blur, gamma 0.6) with the knee flexed
0..``--max-flexion`` deg away from the CT's posture, one view and two (the second
turned 90 deg), refined as ``kneereg register --refine --psf-px 1`` does. Prints and
writes SR (< 5 mm mTRE), median mTRE, verified share and median seconds per setting and
view count, and each case's mTRE side by side, so a speed change can show it costs no
accuracy (issue 21) -- on these cases only; the machine's load is in the table.
"""

from __future__ import annotations

import argparse
import ast
import os
import time
from pathlib import Path

import numpy as np


def parse_setting(text: str) -> dict:
    """``"a=1,b=(2, 3)"`` -> ``{"a": 1, "b": (2, 3)}`` (values as Python literals, else strings)."""
    out: dict = {}
    for item in _split_top(text):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"--set {text!r}: expected key=value[,key=value]")
        try:
            out[key.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            out[key.strip()] = value.strip()
    return out


def _split_top(s: str) -> list[str]:
    """Split on commas outside brackets."""
    parts, depth, cur = [], 0, ""
    for ch in s:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return [p for p in parts + [cur] if p.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--set", dest="settings", action="append", required=True, help="one setting: key=value[,key=value] (repeat)")
    ap.add_argument("--bone", default="femur")
    ap.add_argument("--subjects", type=int, nargs="+", default=None, help="held-out LLP26 subjects (default all six)")
    ap.add_argument("--max-flexion", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--md", default=None)
    a = ap.parse_args()
    for k in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ[k] = str(a.threads)
    import kneereg
    from kneereg.capture import degrade
    from kneereg.geometry import rotation_matrix
    from kneereg.io.ct import CT
    from kneereg.metrics import pose_errors
    from kneereg.phantom.articulate import FlexedKnee
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee
    from kneereg.register import Registrar, default_model_path

    settings = [parse_setting(s) for s in a.settings]
    subjects = a.subjects or list(LLP26_HELD_OUT)
    if any(s not in LLP26_HELD_OUT for s in subjects):
        raise SystemExit(f"--subjects: expected held-out LLP26 subjects {LLP26_HELD_OUT}, got {subjects}")
    # a setting's refine_options go over the CLI's psf
    regs = [Registrar(default_model_path(a.bone), refine=True, threads=a.threads, **{**s, "refine_options": {"psf_px": 1.0, **s.get("refine_options", {})}})
            for s in settings]
    proj = kneereg.Projector()
    load0 = os.getloadavg()
    rows = []  # (subject, views, flexion, [(mtre, success, seconds) per setting])
    for subject in subjects:
        knee = make_llp26_knee(subject, spacing=1.0, seed=subject)
        ct = CT.from_grid(knee.hu, knee.spacing, knee.origin, knee.labels, source=f"llp26-{subject}")
        prepared = [r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, a.bone) for r in regs]
        posed = FlexedKnee(ct, a.bone, ct.bone_to_world @ prepared[0].bone.bone_to_ct())
        rng = np.random.default_rng([a.seed, subject])
        truth = kneereg.sample_training_pose(rng, sod=700.0)
        flexion = float(rng.uniform(0.0, a.max_flexion))
        poses = [truth, kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)]
        rel = [(poses[1] @ truth.inverse()).matrix]
        imgs = [degrade(posed.lines(p, flexion, proj), np.random.default_rng([a.seed, subject, j])) for j, p in enumerate(poses)]
        for views in (1, 2):
            got = []
            for reg, prep in zip(regs, prepared):
                t = time.perf_counter()
                out = reg.register(imgs[:views], [proj] * views, prep, view_poses=rel[: views - 1] or None)
                s = time.perf_counter() - t
                e = pose_errors(prep.points, out.pose, truth).mtre if out.pose is not None else float("inf")
                got.append((e, bool(out.success), s))
            rows.append((subject, views, flexion, got))
            print(f"subject {subject:2d} {views}v flex {flexion:4.1f}: " + " | ".join(f"{e:7.2f} mm {'ok ' if ok else 'no '} {s:5.1f} s" for e, ok, s in got), flush=True)
    load1 = os.getloadavg()
    names = [a.settings[i] for i in range(len(settings))]
    lines = [f"# Registrar options A/B (`examples/option_ab.py`, {a.bone})", "",
             f"Held-out LLP26 subjects {subjects}, one pose each, realistic radiographs, knee flexed 0-{a.max_flexion:.0f} deg from the CT's posture, "
             f"refined (psf 1 px), {a.threads} thread(s); load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end (2 cores).", "",
             "| setting | views | n | SR (< 5 mm) | median mTRE (mm) | verified | median s |", "|---|---|---|---|---|---|---|"]
    for i, name in enumerate(names):
        for views in (1, 2):
            sel = [r[3][i] for r in rows if r[1] == views]
            e = np.array([x[0] for x in sel])
            lines.append(f"| `{name}` | {views} | {len(sel)} | {np.mean(e < 5):.0%} | {np.median(e):.2f} | {np.mean([x[1] for x in sel]):.0%} | {np.median([x[2] for x in sel]):.1f} |")
    lines += ["", "| subject | views | flexion (deg) | " + " | ".join(f"`{n}` mTRE (mm), s" for n in names) + " |", "|---|---|---|" + "---|" * len(names)]
    lines += [f"| {s} | {v} | {f:.1f} | " + " | ".join(f"{e:.2f}, {t:.1f}" for e, _, t in got) + " |" for s, v, f, got in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.md:
        Path(a.md).parent.mkdir(parents=True, exist_ok=True)
        Path(a.md).write_text(text)


if __name__ == "__main__":
    main()
