"""Render AP and lateral DRRs of a few procedural knees: ``docs/phantom_drrs.png``.

    python examples/phantom_figure.py [--patients 4] [--seed 0] [--out docs/phantom_drrs.png]

Each column is one patient of a cohort (``kneereg.phantom.cohort.patient_seed``),
rendered with the Siddon DRR of the full CT (bone and soft tissue), shown like a
radiograph (bright = more attenuation). Row 1: AP view (azimuth 0), row 2: lateral
(azimuth 90).
"""

from __future__ import annotations

import argparse
import time

from kneereg.phantom import KneeParams, make_knee
from kneereg.phantom.cohort import patient_seed
from kneereg.viz import save_knee_views


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/phantom_drrs.png")
    args = ap.parse_args()

    knees = []
    for c in range(args.patients):
        params = KneeParams.sample(patient_seed(args.seed, c))
        t0 = time.perf_counter()
        knee = make_knee(params, spacing=1.0)
        print(f"patient {c}: {knee.hu.shape} built in {time.perf_counter() - t0:.1f} s")
        knees.append((knee, f"{params.side} knee, flex {params.flexion:.0f}°\nvarus {params.varus_valgus:+.0f}°, scale {params.scale:.2f}"))
    save_knee_views(args.out, knees, "kneereg procedural knees: Siddon DRRs of the full CT (AP / lateral)")
    print("wrote", args.out)

if __name__ == "__main__":
    main()
