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

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import kneereg
from kneereg.io.ct import hu_to_mu
from kneereg.phantom import KneeParams, make_knee
from kneereg.phantom.cohort import patient_seed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/phantom_drrs.png")
    args = ap.parse_args()

    # A larger detector than training's 128x128 so the whole knee is in view.
    projector = kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(200, 160))
    fig, axes = plt.subplots(2, args.patients, figsize=(2.6 * args.patients, 6.6), squeeze=False)
    for c in range(args.patients):
        params = KneeParams.sample(patient_seed(args.seed, c))
        t0 = time.perf_counter()
        knee = make_knee(params, spacing=1.0)
        dt = time.perf_counter() - t0
        vol = kneereg.Volume(hu_to_mu(knee.hu), spacing=knee.spacing, origin=knee.origin)
        for r, (view, az) in enumerate((("AP", 0.0), ("lateral", 90.0))):
            img = kneereg.render_drr(vol, kneereg.Pose.canonical_view(az, sod=700.0), projector)
            lo, hi = np.percentile(img, [1.0, 99.7])
            ax = axes[r, c]
            ax.imshow(np.clip((img - lo) / (hi - lo), 0, 1) ** 1.3, cmap="gray")
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(f"{params.side} knee, flex {params.flexion:.0f}°\nvarus {params.varus_valgus:+.0f}°, scale {params.scale:.2f}", fontsize=8)
            if c == 0:
                ax.set_ylabel(view)
        print(f"patient {c}: {knee.hu.shape} built in {dt:.1f} s")
    fig.suptitle("kneereg procedural knees: Siddon DRRs of the full CT (AP / lateral)", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
