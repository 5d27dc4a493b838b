"""`kneereg segment` on held-out real knees (issue 20, item 2).

    python examples/segment_study.py [--poses 4] [--md results/segment.md] [--knee-model python/kneereg/assets/models/knee.pt]

The six held-out LLP26 subjects (never trained on), 1 mm, each at ``--poses``
training-range poses centred on the joint, rendered as bone-only DRRs (every bone, no
tissue) and as realistic radiographs (all tissue, photon noise, 1 px blur, gamma 0.6).
Score: the share of single-bone pixels (exactly one bone's projected labels on the
ray) given the right bone (kneereg.segment.single_bone_accuracy); per bone, the share
of that bone's single-bone pixels labelled as it (the fibula has no model: its pixels
count as misses). With ``--knee-model`` (a whole-knee model, bone ``knee``), also the
paper's 2D-3D bone-identity consistency (every single-bone pixel's nearest CT point on
the right bone, whatever the foreground head says: kneereg.identity) and the
segmentation through that one model (foreground pixels routed by their matched point).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from kneereg.anatomy import anatomical_frames, knee_side
from kneereg.capture import degrade
from kneereg.data.bone import BONES
from kneereg.geometry import Projector, sample_training_pose
from kneereg.io.ct import CT
from kneereg.phantom.articulate import bone_volumes, render_posture
from kneereg.register import Registrar, default_model_path, shipped_models
from kneereg.identity import identity_consistency, match_every_pixel, point_labels, transfer_labels
from kneereg.segment import MIN_CONFIDENCE, projected_labels, segment_radiograph, single_bone_accuracy


def main() -> None:
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--seed", type=int, default=200)
    ap.add_argument("--md", default="results/segment.md")
    ap.add_argument("--knee-model", default=None, help="a whole-knee model: also its identity consistency and segmentation")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    bones = [b for b in BONES if b in shipped_models()]
    knee = Registrar(a.knee_model, verification=None, refine_volume="attenuation") if a.knee_model else None
    if knee is not None and knee.bone_name != "knee":
        raise SystemExit(f"--knee-model {a.knee_model}: trained for {knee.bone_name!r}, not the whole knee")
    regs = {b: Registrar(default_model_path(b), verification=None, refine_volume="attenuation") for b in bones}
    proj = Projector()
    acc: dict[str, list[float]] = {"bone": [], "realistic": []}
    per: dict[tuple[str, str], list[float]] = {}
    ident: dict[str, list[float]] = {"bone": [], "realistic": []}
    kseg: dict[str, list[float]] = {"bone": [], "realistic": []}
    for s in LLP26_HELD_OUT:
        k = make_llp26_knee(s, spacing=1.0, seed=s)
        ct = CT.from_grid(k.hu, k.spacing, k.origin, k.labels, source=f"llp26-{s}")
        side = knee_side(ct.labels, ct.affine, BONES)
        centre = anatomical_frames(ct.labels, ct.affine, BONES, side)["femur"][:3, 3]
        prep = {b: r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, b) for b, r in regs.items()}
        kprep = knee.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "knee") if knee is not None else None
        klab = point_labels(kprep) if kprep is not None else None
        vols = bone_volumes(ct, BONES)
        rng = np.random.default_rng([a.seed, s])
        for _ in range(a.poses):
            T = sample_training_pose(rng, sod=700.0)
            shift = np.eye(4)
            shift[:3, 3] = -centre
            cam = T.matrix @ shift
            poses = {b: cam for b in BONES}
            truth, count = projected_labels(ct, poses, proj, BONES)
            line = render_posture(ct, vols, poses, proj)
            bone_only = render_posture(ct, {b: v for b, v in vols.items() if b != "tissue"}, poses, proj)
            for kind, img in (("bone", bone_only.astype(np.float32)), ("realistic", degrade(line, rng))):
                seg, _ = segment_radiograph(img, proj, regs, prep, BONES)
                acc[kind].append(single_bone_accuracy(seg, truth, count))
                for b, v in BONES.items():
                    m = (count == 1) & (truth == v)
                    if m.any():
                        per.setdefault((kind, b), []).append(float((seg[m] == v).mean()))
                if knee is not None:
                    mk = match_every_pixel(knee, img, proj, kprep)
                    ident[kind].append(identity_consistency(mk, klab, truth, count))
                    kseg[kind].append(single_bone_accuracy(transfer_labels(mk, klab, proj.shape, MIN_CONFIDENCE), truth, count))
        print(f"llp26-{s}: bone-only {np.mean(acc['bone'][-a.poses:]):.3f}, realistic {np.mean(acc['realistic'][-a.poses:]):.3f}", flush=True)
    md = ["# `kneereg segment` on held-out real knees (`examples/segment_study.py`)", "",
          f"Six held-out LLP26 subjects x {a.poses} poses; models: {', '.join(bones)} (one per bone" + ("" if set(BONES) <= set(bones) else f"; none for {', '.join(b for b in BONES if b not in bones)}: its pixels count as misses") + ").", "",
          "| image | single-bone pixels right (mean) | " + " | ".join(BONES) + " |", "|---|---|" + "---|" * len(BONES)]
    for kind in acc:
        md.append(f"| {kind} | **{np.mean(acc[kind]):.1%}** | " + " | ".join(f"{np.mean(per.get((kind, b), [np.nan])):.1%}" for b in BONES) + " |")
    if knee is not None:
        md += ["", f"Whole-knee model `{a.knee_model}` (one embedding, no bone label; kneereg.identity):", "",
               "| image | identity consistency (every single-bone pixel) | segmentation through it (foreground > 0.5) |", "|---|---|---|"]
        md += [f"| {kind} | **{np.mean(ident[kind]):.1%}** | {np.mean(kseg[kind]):.1%} |" for kind in ident]
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
