"""Fine-tuning only the 2-D encoder on a new detector's films (issue 20, item 4).

    python examples/finetune_new_detector.py [--films 20] [--steps 150] [--md results/finetune.md]

A simulated "new detector" unlike anything in training: the raw "for processing"
export of a flat panel -- detected counts, linear, not log-transformed, so bone is dark
(training images are log attenuation, bone bright) -- with 2.2 px blur (training <= 1.2)
and photon noise. Films for fine-tuning: LLP26
*training* subjects (the CTs a user would have), ``--films`` of them at training-range
poses with their true poses (as ``kneereg register --refine`` would give). Evaluation
films: the six *held-out* subjects, 2 poses each, never used for fine-tuning. Reports
the femur model's correspondence accuracy (< 3 px) on the new detector and on the
standard realistic radiograph, before and after, and the fine-tuning time.
"""

from __future__ import annotations

import argparse
import copy
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from kneereg.anatomy import anatomical_frames, knee_side
from kneereg.capture import degrade
from kneereg.data.bone import BONES
from kneereg.finetune import Film, FinetuneConfig, film_accuracy, finetune
from kneereg.geometry import Projector, sample_training_pose
from kneereg.io.ct import CT
from kneereg.models.model import CorrespondenceModel
from kneereg.phantom.articulate import bone_volumes, render_posture
from kneereg.register import default_model_path, model_id


def new_detector(line: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    counts = np.maximum(rng.poisson(ndimage.gaussian_filter(2e4 * np.exp(-line), 2.2)), 1).astype(np.float64)
    return (counts / counts.max()).astype(np.float32)


def films_of(subjects, poses: int, seed: int, make) -> dict[str, list[Film]]:
    from kneereg.phantom.llp26 import make_llp26_knee

    out: dict[str, list[Film]] = {"new": [], "standard": []}
    proj = Projector()
    for s in subjects:
        k = make_llp26_knee(s, spacing=1.0, seed=s)
        aff = np.diag([*k.spacing, 1.0])
        aff[:3, 3] = k.origin
        ct = CT(hu=k.hu, affine=aff, labels=k.labels, source=f"llp26-{s}")
        centre = anatomical_frames(ct.labels, ct.affine, BONES, knee_side(ct.labels, ct.affine, BONES))["femur"][:3, 3]
        vols = bone_volumes(ct, BONES)
        rng = np.random.default_rng([seed, s])
        for _ in range(poses):
            shift = np.eye(4)
            shift[:3, 3] = -centre
            cam = sample_training_pose(rng, sod=700.0).matrix @ shift
            line = render_posture(ct, vols, {b: cam for b in BONES}, proj)
            out["new"].append(Film(make(line, rng), proj, cam, ct, f"llp26-{s}"))
            out["standard"].append(Film(degrade(line, rng), proj, cam, ct, f"llp26-{s}"))
    return out


def main() -> None:
    from kneereg.phantom.llp26 import LLP26_HELD_OUT, LLP26_TRAIN

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--films", type=int, default=20)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=31)
    ap.add_argument("--md", default="results/finetune.md")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    per = 4
    train = films_of(LLP26_TRAIN[: (a.films + per - 1) // per], per, a.seed, new_detector)["new"][: a.films]
    evals = films_of(LLP26_HELD_OUT, 2, a.seed + 1, new_detector)
    base = CorrespondenceModel.load(default_model_path("femur"))
    before = {k: film_accuracy(base, v, "femur") for k, v in evals.items()}
    model = copy.deepcopy(base)
    t0 = time.perf_counter()
    finetune(model, train, FinetuneConfig(steps=a.steps, seed=a.seed), progress=lambda s, l: print(f"step {s}: loss {l:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True))
    minutes = (time.perf_counter() - t0) / 60
    after = {k: film_accuracy(model, v, "femur") for k, v in evals.items()}
    md = ["# Fine-tuning the 2-D encoder on a new detector (`examples/finetune_new_detector.py`)", "",
          f"Shipped femur model (id {model_id(base)}); {len(train)} films of LLP26 training subjects (new detector: raw linear counts, bone dark, 2.2 px blur), "
          f"{a.steps} steps of 4 films, {minutes:.1f} CPU minutes (one thread, a shared machine); evaluated on 12 films of the six "
          "held-out subjects, never used for fine-tuning.", "",
          "| evaluation films | accuracy before | after | change |", "|---|---|---|---|"]
    for k in evals:
        md.append(f"| {'new detector' if k == 'new' else 'standard realistic radiograph'} | {before[k]:.3f} | {after[k]:.3f} | {after[k] - before[k]:+.3f} |")
    Path(a.md).write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
