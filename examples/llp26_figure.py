"""Render AP and lateral DRRs of a few LLP26 knees: ``docs/llp26_drrs.png``.

    pip install 'kneereg[llp26]'   # musculoskeletal-models==0.2.4, MPL-2.0
    python examples/llp26_figure.py [--subjects 0 9 17] [--seed 0] [--out docs/llp26_drrs.png]

Each column is one LLP26 subject (real CT-derived bone shapes, articulated and
turned into a CT-like volume by ``kneereg.phantom.llp26.make_llp26_knee``),
rendered with the Siddon DRR of the full CT (bone and soft tissue), shown like a
radiograph (bright = more attenuation). Row 1: AP view (azimuth 0), row 2:
lateral (azimuth 90). Bone shapes: LLP26 shape model, MPL-2.0 (see
LICENSES/LLP26-MPL-2.0.txt).
"""

from __future__ import annotations

import argparse
import time

from kneereg.phantom.cohort import patient_seed
from kneereg.phantom.llp26 import make_llp26_knee, subject_split
from kneereg.viz import save_knee_views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=[0, 9, 17])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/llp26_drrs.png")
    args = ap.parse_args()

    knees = []
    for c, subject in enumerate(args.subjects):
        t0 = time.perf_counter()
        knee = make_llp26_knee(subject, spacing=1.0, seed=patient_seed(args.seed, c))
        print(f"subject {subject}: {knee.hu.shape} built in {time.perf_counter() - t0:.1f} s")
        p = knee.params
        knees.append((knee, f"LLP26 subject {subject} ({subject_split(subject)})\n{p.side} knee, flex {p.flexion:.0f}°, varus {p.varus_valgus:+.0f}°"))
    save_knee_views(args.out, knees, "kneereg LLP26 knees (real bone shapes, MPL-2.0): Siddon DRRs of the full CT (AP / lateral)")
    print("wrote", args.out)

if __name__ == "__main__":
    main()
