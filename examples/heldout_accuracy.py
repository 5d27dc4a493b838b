"""Correspondence accuracy (< 3 px, the training metric) of models on held-out knees.

    python examples/heldout_accuracy.py --models python/kneereg/assets/models/femur.pt training/femur/last.pt
    python examples/heldout_accuracy.py --set procedural --models ...

Sets: ``llp26`` -- the held-out LLP26 subjects 4, 9, 14, 19, 22, 25 (never trained on);
``procedural`` -- phantom seeds 1028-1031 (the shipped models' held-out split).
Conditions: ``bone`` (bone-only DRR), ``full`` (the whole knee, clean line integrals)
and ``realistic`` (the whole knee through kneereg.capture.degrade: photon noise, 1 px
blur, display gamma 0.6). ``--flexion-deg D`` re-poses the whole-knee views: the other
bones flexed D deg away from the CT's posture (kneereg.data.posture, the training
stream's re-posing; the model's bone and its views unchanged). Each model is evaluated
on the same views (8 fixed poses per knee). Prints one line per model and condition;
``--json`` appends them to a file.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from kneereg.capture import degrade
from kneereg.data.dataset import DataConfig, DrrDataset, collate
from kneereg.data.patients import PatientSpec, build_patient
from kneereg.models.model import CorrespondenceModel
from kneereg.train import evaluate


def knees(name: str):
    if name == "llp26":
        from kneereg.phantom.llp26 import LLP26_HELD_OUT, make_llp26_knee

        for s in LLP26_HELD_OUT:
            yield f"llp26-{s}", make_llp26_knee(s, spacing=1.0, seed=s)
    else:
        from kneereg.phantom import make_knee

        for seed in (1028, 1029, 1030, 1031):
            yield f"procedural-{seed}", make_knee(seed, spacing=1.0)


def patients(model: CorrespondenceModel, raw: list) -> list:
    """The knees ``raw`` ((name, knee) pairs) prepared for ``model``'s bone and grid."""
    mc = model.config
    return [build_patient(PatientSpec("cohort", kid, mc.bone, mc.grid_size, mc.grid_spacing, keep_full=True, pool_size=20000), knee=k, source=kid)
            for kid, k in raw]


def view_batches(pats: list, condition: str, views: int, n_points: int = 2048, flexion_deg: float = 0.0):
    """One collated batch per knee: ``views`` fixed poses (seed 4242, no augmentation),
    rendered for ``condition`` (``bone``, ``full`` or ``realistic``: the whole knee
    through kneereg.capture.degrade with a per-view seed), the other bones flexed
    ``flexion_deg`` away from the CT's posture in the whole-knee ones."""
    flexed = bool(flexion_deg) and condition != "bone"
    # re-posing belongs to the training stream: that stream, its image randomisation off
    cfg = DataConfig(render="bone" if condition == "bone" else "full", views_per_volume=views, pool_size=20000, n_points=n_points,
                     p_articulate=1.0 if flexed else 0.0, articulate_deg=(flexion_deg, flexion_deg), augment={"enabled": False})
    ds = DrrDataset(pats, cfg, views, seed=4242, num_batches=len(pats), augment=flexed, order="cycle")
    for b in range(len(pats)):
        samples = ds.batch_samples(b)
        if condition == "realistic":
            for j, s in enumerate(samples):
                s["drr"] = torch.from_numpy(degrade(s["drr"][0].numpy(), np.random.default_rng([b, j])))[None]
        yield collate(samples)


def append_json(path: str | None, rows: list[dict]) -> None:
    """Append ``rows`` to the JSON list in ``path`` (created if missing; nothing if None)."""
    if path:
        p = Path(path)
        old = json.loads(p.read_text()) if p.exists() else []
        p.write_text(json.dumps(old + rows, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--set", choices=["llp26", "procedural"], default="llp26")
    ap.add_argument("--conditions", nargs="+", default=["bone", "full", "realistic"])
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--json", default=None)
    ap.add_argument("--flexion-deg", type=float, default=0.0, help="the other bones flexed this far away from the CT's posture (whole-knee conditions)")
    ap.add_argument("--steps", type=int, nargs="*", default=None, help="the fine-tune step of each model, for the learning curve (default: the model's meta step)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    models = [CorrespondenceModel.load(m) for m in args.models]
    raw = list(knees(args.set))
    results = []
    steps = args.steps if args.steps else [int(m.meta.get("step", 0)) for m in models]
    for path, model, step in zip(args.models, models, steps):
        mc = model.config
        pats = patients(model, raw)
        for cond in args.conditions:
            t = time.perf_counter()
            m = evaluate(model, view_batches(pats, cond, args.views, flexion_deg=args.flexion_deg), torch.device("cpu"))
            row = {"model": path, "bone": mc.bone, "step": step, "set": args.set, "condition": cond, "flexion_deg": args.flexion_deg, **m, "seconds": time.perf_counter() - t}
            results.append(row)
            print(f"{path:50s} {args.set:10s} {cond:10s} flexed {args.flexion_deg:5.1f} acc {m['val_acc']:.3f} (chance {m['val_chance']:.3f}, fg IoU {m['val_fg_iou']:.2f})", flush=True)
    append_json(args.json, results)


if __name__ == "__main__":
    main()
