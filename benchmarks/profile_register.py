"""Where a registration with refinement spends its seconds (issue 21, item 2).

    python benchmarks/profile_register.py [--bone femur] [--subject 4] [--poses 2] [--md benchmarks/results/register_profile.md]
    python benchmarks/profile_register.py --merge-mm 0 2 --md benchmarks/results/register_profile_merge.md
    python benchmarks/profile_register.py --render siddon slabs --md benchmarks/results/register_profile_slabs.md

``--merge-mm`` / ``--render``: arms of ``Registrar(merge_mm=)`` / of the refinement's DRR
method (``refine_pose(render_method=)``) run case by case in one process, so their times
compare (this machine's speed drifts within the hour).

One held-out LLP26 knee (``make_llp26_knee(subject)``, 1 mm), ``--poses`` training-range
poses, each registered from one and two views, as a bone-only DRR and as a realistic
radiograph (whole knee, photon noise, 1 px blur, gamma 0.6; ``psf_px=1``), exactly as
``kneereg register --refine`` does. Each registration runs under cProfile; the time of
every call is given to one stage by the innermost kneereg or library function it is in:

* **render**: the Rust DRR renderer (``_core.render_drr*``);
* **similarity**: image filters and similarity arithmetic (``_core.similarity_features``, :mod:`kneereg.similarity`,
  :mod:`kneereg.display`, scipy.ndimage, cv2, numpy reductions called from them or from
  :mod:`kneereg.refine`);
* **LM + bookkeeping**: the rest of :mod:`kneereg.refine` (Jacobian assembly, solves,
  pyramids, Python);
* **encoders**: torch (2-D encoder; the CT side is prepared before timing);
* **PnP + matching**: ``_core.solve_pnp*``, ``_core.match_features``;
* **verify**: :mod:`kneereg.verify` (its silhouette render is counted under render);
* **other**: everything else.

Also counted: renders, ``refine_pose`` calls (hypotheses x passes) and hypotheses. The
machine (2 cores) may be shared; the shares matter more than the absolute seconds.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import time
from pathlib import Path

import numpy as np

import kneereg
from kneereg.capture import realistic_radiograph
from kneereg.geometry import rotation_matrix
from kneereg.io.ct import hu_to_mu
from kneereg.register import Registrar, default_model_path

STAGES = ("render", "similarity", "LM + bookkeeping", "encoders", "PnP + matching", "verify", "other")


def _stage(file: str, fn: str) -> str | None:
    """The stage a profiled function's own time belongs to (None: attribute to caller)."""
    if "_core" in fn and ("render" in fn):
        return "render"
    if "_core" in fn and "similarity" in fn:
        return "similarity"
    if "_core" in fn and ("pnp" in fn or "match" in fn):
        return "PnP + matching"
    if "torch" in file:
        return "encoders"
    if file.endswith("kneereg/verify.py"):
        return "verify"
    if file.endswith(("kneereg/similarity.py", "kneereg/display.py")):
        return "similarity"
    if file.endswith("kneereg/refine.py"):
        return "LM + bookkeeping"
    if "scipy/ndimage" in file or "cv2" in fn or "cv2" in file:
        return "similarity"
    return None


def profile(call) -> tuple[float, dict[str, float], int, int]:
    pr = cProfile.Profile()
    t = time.perf_counter()
    pr.enable()
    call()
    pr.disable()
    wall = time.perf_counter() - t
    st = pstats.Stats(pr)
    out = dict.fromkeys(STAGES, 0.0)
    renders = refines = 0
    for (file, _line, fn), (cc, _nc, tt, _ct, callers) in st.stats.items():  # type: ignore[attr-defined]
        stage = _stage(file, fn)
        if stage is None:
            # numpy / builtins: to the stage of the calling kneereg module
            stage = "other"
            for (cfile, _cl, cfn) in callers:
                if cfile.endswith(("kneereg/similarity.py", "kneereg/display.py")):
                    stage = "similarity"
                    break
                if cfile.endswith("kneereg/refine.py"):
                    stage = "similarity" if fn.startswith(("<method 'sum'", "<method 'mean'", "<built-in method numpy")) or "ufunc" in fn else "LM + bookkeeping"
                    break
                s2 = _stage(cfile, cfn)
                if s2:
                    stage = s2
                    break
        out[stage] += tt
        if stage == "render" and "_core" in fn:
            renders += cc
        if fn == "refine_pose" and file.endswith("kneereg/refine.py"):
            refines += cc
    scale = wall / max(sum(out.values()), 1e-9)  # profiler overhead spread evenly
    return wall, {k: v * scale for k, v in out.items()}, renders, refines


def main() -> None:
    from kneereg.phantom.llp26 import make_llp26_knee

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bone", default="femur")
    ap.add_argument("--subject", type=int, default=4)
    ap.add_argument("--poses", type=int, default=2)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--jacobian", default="central", choices=["central", "analytic"], help="the refinement's Jacobian (refine_pose's jacobian)")
    ap.add_argument("--merge-mm", nargs="+", type=float, default=[0.0], metavar="MM",
                    help="arms, interleaved case by case: the registrars' merge_mm (0: every hypothesis finished)")
    ap.add_argument("--render", nargs="+", default=["siddon"], choices=["siddon", "trilinear", "slices", "slabs"], metavar="METHOD",
                    help="arms, interleaved case by case: the refinement's DRR method for the moving volumes")
    ap.add_argument("--md", default=str(Path(__file__).parent / "results" / "register_profile.md"))
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    load = os.getloadavg()
    knee = make_llp26_knee(a.subject, spacing=1.0, seed=a.subject)
    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)
    jac = {"jacobian": a.jacobian}
    arms = [(m or None, r) for m in a.merge_mm for r in a.render]
    kinds = {"bone-only DRR": dict(refine_volume="attenuation", refine_options=jac), "realistic radiograph": dict(refine_options={"psf_px": 1.0, **jac})}

    def options(kw: dict, render: str) -> dict:
        return {**kw, "refine_options": {**kw["refine_options"], **({} if render == "siddon" else {"render_method": render})}}

    regs = {(kind, m, r): Registrar(default_model_path(a.bone), refine=True, merge_mm=m, **options(kw, r)) for kind, kw in kinds.items() for m, r in arms}
    cts = {k: regs[(k, *arms[0])].prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, a.bone) for k in kinds}
    proj = kneereg.Projector()
    rng = np.random.default_rng(a.seed)
    rows = []
    for k in range(a.poses):
        truth = kneereg.sample_training_pose(rng, sod=700.0)
        poses = [truth, kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)]
        rel = [(poses[1] @ truth.inverse()).matrix]
        ct0 = cts["bone-only DRR"]
        imgs = {"bone-only DRR": [kneereg.render_drr(ct0.bone.volume, p, proj) for p in poses],
                "realistic radiograph": [realistic_radiograph(whole, kneereg.Pose.from_matrix(p.matrix @ ct0.bone.ct_to_bone), proj, np.random.default_rng([a.seed, k, j])) for j, p in enumerate(poses)]}
        for (kind, merge, render), reg in regs.items():
            for views in (1, 2):
                box: dict = {}

                def call() -> None:
                    box["out"] = reg.register(imgs[kind][:views], [proj] * views, cts[kind], view_poses=rel[: views - 1] or None)

                wall, stages, renders, refines = profile(call)
                out = box["out"]
                err = float("nan") if out.pose is None else float(np.linalg.norm((out.pose.apply(ct0.points[:500]) - truth.apply(ct0.points[:500])), axis=1).mean())
                rows.append({"kind": kind, "merge": merge, "render": render, "views": views, "wall": wall, "stages": stages, "renders": renders, "refines": refines,
                             "hyp": len(out.hypotheses or [1]), "fin": sum(bool(h["finished"]) for h in out.hypotheses) if out.hypotheses else 1, "mtre": err, "ok": out.success})
                print(f"pose {k} {kind} merge {merge} {render} {views}v: {wall:.1f} s, {renders} renders, {refines} refinements, mTRE {err:.2f} mm, "
                      + ", ".join(f"{s} {v:.2f}" for s, v in stages.items()), flush=True)
    md = [f"# Where a registration's seconds go (`benchmarks/profile_register.py`, {a.bone})", "",
          f"Held-out LLP26 subject {a.subject}, {a.poses} poses, `--refine` as the CLI runs it; cProfile, one torch thread; "
          f"1-min load average {load[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end (2 cores; above 1, other work shared them: the shares matter more than the seconds).", "",
          "| image | merge_mm | render | views | median s | " + " | ".join(STAGES) + " | renders | refine_pose calls | hypotheses (finished) | median mTRE (mm) | mTRE per pose (mm) |",
          "|---|---|---|---|---|" + "---|" * len(STAGES) + "---|---|---|---|---|"]
    for kind, merge, render in regs:
        for views in (1, 2):
            sub = [r for r in rows if r["kind"] == kind and r["merge"] == merge and r["render"] == render and r["views"] == views]
            wall = float(np.median([r["wall"] for r in sub]))
            shares = [np.median([r["stages"][s] / r["wall"] for r in sub]) for s in STAGES]
            per_pose = " / ".join(f"{r['mtre']:.2f}" for r in sub)
            md.append(f"| {kind} | {merge or '-'} | {render} | {views} | {wall:.1f} | " + " | ".join(f"{x:.0%}" for x in shares)
                      + f" | {int(np.median([r['renders'] for r in sub]))} | {int(np.median([r['refines'] for r in sub]))} | {int(np.median([r['hyp'] for r in sub]))} ({int(np.median([r['fin'] for r in sub]))}) | {np.median([r['mtre'] for r in sub]):.2f} | {per_pose} |")
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
