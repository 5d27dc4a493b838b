"""How the slab march's accuracy depends on the view, with and without the shear.

    python examples/slab_shear_accuracy.py [--out docs/slab_shear.png]

A 128^3 block of a procedural knee with all its tissue (the DRR benchmark's
``bone_volume``), 128^2 detector, views turned 0-90 deg about the CT's long axis. For
each view and planes-per-sample k, the relative L1 distance of the slab march to a fine
trilinear march (0.1 mm samples) on the axis-aligned stack (``slab_rays`` along the CT's
axis) and on the stack sheared along the view's rays (``render_drr``'s default). The
dashed line is the DRR benchmark's matched-accuracy tolerance (5e-3).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "benchmarks"))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(HERE.parent / "docs" / "slab_shear.png"))
    p.add_argument("--azimuths", type=float, nargs="+", default=[0, 10, 20, 30, 40, 45, 50, 60, 70, 80, 90])
    p.add_argument("--planes", type=int, nargs="+", default=[4, 8, 12])
    a = p.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import kneereg
    from drr import bone_volume, centred_view

    vol, _ = bone_volume()
    proj = kneereg.Projector()
    along_axis = np.array([[0.0, 1.0, 0.0]])  # one ray along the CT's axis 1: no shear on any copy
    rows = []
    for az in a.azimuths:
        pose = centred_view(vol, az, 700.0)
        ref = kneereg.render_drr(vol, pose, proj, method="trilinear", step=0.1)
        err = lambda img: float(np.abs(img - ref).sum() / np.abs(ref).sum())  # noqa: E731
        for k in a.planes:
            aligned = err(kneereg.render_drr(vol, pose, proj, method="slabs", step=float(k), slab_rays=along_axis))
            sheared = err(kneereg.render_drr(vol, pose, proj, method="slabs", step=float(k)))
            rows.append((az, k, aligned, sheared))
            print(f"azimuth {az:4.0f} deg, k={k:2d}: axis-aligned {aligned:.1e}, sheared {sheared:.1e}", flush=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for i, k in enumerate(a.planes):
        sel = [r for r in rows if r[1] == k]
        ax.plot([r[0] for r in sel], [r[2] for r in sel], "--", color=f"C{i}", marker="o", ms=3, label=f"axis-aligned stack, k={k}")
        ax.plot([r[0] for r in sel], [r[3] for r in sel], "-", color=f"C{i}", marker="s", ms=3, label=f"sheared along the view, k={k}")
    ax.axhline(5e-3, color="k", lw=0.8, ls=":", label="benchmark tolerance 5e-3")
    ax.set_yscale("log")
    ax.set_xlabel("view azimuth about the CT's long axis (deg; 0 = AP, 90 = lateral)")
    ax.set_ylabel("rel. L1 to a fine trilinear march")
    ax.set_title("slab march, 128^3 knee block at 1 mm, 128^2 detector")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=120)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
