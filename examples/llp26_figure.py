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

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import kneereg
from kneereg.io.ct import hu_to_mu
from kneereg.phantom.cohort import patient_seed
from kneereg.phantom.llp26 import make_llp26_knee, subject_split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, nargs="+", default=[0, 9, 17])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/llp26_drrs.png")
    args = ap.parse_args()

    projector = kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(200, 160))
    n = len(args.subjects)
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n, 6.6), squeeze=False)
    for c, subject in enumerate(args.subjects):
        t0 = time.perf_counter()
        knee = make_llp26_knee(subject, spacing=1.0, seed=patient_seed(args.seed, c))
        dt = time.perf_counter() - t0
        vol = kneereg.Volume(hu_to_mu(knee.hu), spacing=knee.spacing, origin=knee.origin)
        for r, (view, az) in enumerate((("AP", 0.0), ("lateral", 90.0))):
            img = kneereg.render_drr(vol, kneereg.Pose.canonical_view(az, sod=700.0), projector)
            lo, hi = np.percentile(img, [1.0, 99.7])
            ax = axes[r, c]
            ax.imshow(np.clip((img - lo) / (hi - lo), 0, 1) ** 1.3, cmap="gray")
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(
                    f"LLP26 subject {subject} ({subject_split(subject)})\n"
                    f"{knee.params.side} knee, flex {knee.params.flexion:.0f}°, varus {knee.params.varus_valgus:+.0f}°",
                    fontsize=8,
                )
            if c == 0:
                ax.set_ylabel(view)
        print(f"subject {subject}: {knee.hu.shape} built in {dt:.1f} s")
    fig.suptitle("kneereg LLP26 knees (real bone shapes, MPL-2.0): Siddon DRRs of the full CT (AP / lateral)", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
