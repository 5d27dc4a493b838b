"""Bone-identity consistency of whole-knee models on the same views of cohort knees.

    python examples/identity_validation.py --cohort data/llp26-ssm-val --models python/kneereg/assets/models/knee.pt training/knee-refine/last.pt [--poses 4]

For choosing between checkpoints on *validation* knees (a cohort written by ``kneereg
synth``, e.g. the shape-model knees the training config holds out as ``val_patients``),
so that held-out subjects only report. Bone-only DRRs of the whole knee (every bone) at
``--poses`` training-range poses per knee (seeded), scored as ``kneereg.identity`` does
(single-bone pixels whose nearest CT point lies on their bone). Checkpoints (``last.pt``)
are exported to a temporary model file first. Prints mean and median per model.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kneereg.drr import render_drr
from kneereg.geometry import Projector, sample_training_pose
from kneereg.identity import identity_consistency, match_every_pixel, point_labels, single_bone_truth
from kneereg.io.ct import load_ct
from kneereg.register import Registrar


def _model_file(path: str, tmp: Path) -> str:
    """``path`` if it is a model file, else a model exported from the training checkpoint."""
    import torch

    from kneereg.train import export_model

    ck = torch.load(path, map_location="cpu", weights_only=False)
    if isinstance(ck, dict) and "optimizer" in ck:
        out = tmp / f"{Path(path).parent.name}-{ck.get('step', 'x')}.pt"
        export_model(path, str(out))
        return str(out)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cohort", required=True, help="a cohort directory (patient_*/ct.nii.gz, labels.nii.gz)")
    ap.add_argument("--models", nargs="+", required=True, help="whole-knee model files or training checkpoints")
    ap.add_argument("--poses", type=int, default=4)
    ap.add_argument("--seed", type=int, default=300)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    knees = sorted(p for p in Path(a.cohort).glob("patient_*") if (p / "ct.nii.gz").is_file())
    if not knees:
        raise SystemExit(f"--cohort {a.cohort}: no patient_*/ct.nii.gz there")
    proj = Projector()
    with tempfile.TemporaryDirectory() as tmp:
        regs = [Registrar(_model_file(m, Path(tmp)), verification=None, refine_volume="attenuation") for m in a.models]
        for m, r in zip(a.models, regs):
            if r.bone_name != "knee":
                raise SystemExit(f"--models {m}: trained for {r.bone_name!r}, not the whole knee")
        scores: list[list[float]] = [[] for _ in regs]
        rng = np.random.default_rng(a.seed)
        for k in knees:
            ct = load_ct(k / "ct.nii.gz", k / "labels.nii.gz")
            poses = [sample_training_pose(rng) for _ in range(a.poses)]
            for r, out in zip(regs, scores):
                prep = r.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, "knee")
                labels = point_labels(prep)
                for truth in poses:
                    m = match_every_pixel(r, render_drr(prep.bone.volume, truth, proj), proj, prep)
                    lab, count = single_bone_truth(prep, truth, proj)
                    out.append(identity_consistency(m, labels, lab, count))
            print(k.name, " ".join(f"{100 * np.mean(s[-a.poses:]):.1f}%" for s in scores), flush=True)
    for m, s in zip(a.models, scores):
        print(f"{m}: identity mean {100 * np.mean(s):.2f}%, median {100 * np.median(s):.2f}% ({len(s)} views)")


if __name__ == "__main__":
    main()
