"""The DRR's pose derivative: kneereg's closed-form pass vs nanodrr's autograd, same input.

    python benchmarks/drr_jacobian.py [--threads 1] [--repeats 10] [--samples 128] [--md benchmarks/results/drr_jacobian.md]

One process, one volume, pose and detector: the femur of ``make_knee(0)`` at 1 mm (its
bone contrast, cropped to its non-zero box as the refinement renders it), the paper's
detector (128 x 128, 1.6 mm, sdd 1000 mm), an AP view at 700 mm. What an LM step needs
is the derivative of every pixel with respect to the six pose parameters:

* kneereg: :func:`kneereg.drr.render_drr_jacobian` (the slice march differentiated in
  closed form, one pass); also the 12 central-difference probe renders (Siddon) it
  replaces in the refinement;
* nanodrr 0.1.7: :func:`kneereg.baselines.nanodrr.pose_jacobian` (``torch.func.jacfwd``
  through its renderer, ``--samples`` per ray), and, for scale, one forward + backward of
  a scalar loss (the gradient an Adam step uses: less than the Jacobian).

Prints medians of ``--repeats`` runs of each, the ratio, and how far the two Jacobians
differ (rel. L1 per parameter; different interpolants, so not zero); writes ``--md``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--samples", type=int, default=128, help="nanodrr samples per ray")
    p.add_argument("--md", default=str(HERE / "results" / "drr_jacobian.md"))
    a = p.parse_args(argv)
    for k in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ[k] = str(a.threads)
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    import kneereg
    from kneereg.baselines.nanodrr import pose_jacobian, pose_to_nanodrr, to_nanodrr
    from kneereg.drr import render_drr_jacobian
    from kneereg.io.ct import hu_to_mu
    from kneereg.phantom import make_knee
    from kneereg.refine import bone_contrast

    knee = make_knee(0, spacing=1.0)
    bone = bone_contrast(kneereg.Volume(np.where(knee.labels == 1, hu_to_mu(knee.hu), 0), knee.spacing, knee.origin))
    nz = np.argwhere(bone.data != 0)
    lo, hi = np.maximum(nz.min(0) - 1, 0), np.minimum(nz.max(0) + 2, bone.shape)
    vol = kneereg.Volume(np.ascontiguousarray(bone.data[tuple(slice(x, y) for x, y in zip(lo, hi))]), tuple(bone.spacing), bone.origin + lo * bone.spacing)
    w = vol.data[tuple((nz - lo).T)].astype(np.float64)
    centre = ((vol.origin + (nz - lo) * vol.spacing) * w[:, None]).sum(0) / w.sum()
    base = kneereg.Pose.canonical_view(0.0)
    pose = kneereg.Pose(base.R, np.array([0.0, 0.0, 700.0]) - base.R @ centre)
    proj = kneereg.Projector()

    def median_time(fn) -> float:
        fn()  # warm-up
        ts = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    from kneereg.geometry import rotation_matrix

    def probes() -> np.ndarray:
        out = []
        for s in (1.0, -1.0):
            for k in range(6):
                e = np.zeros(6)
                e[k] = s * (1e-3 if k < 3 else 0.5)
                R = rotation_matrix(e[:3]) @ pose.R
                out.append(kneereg.Pose(R, pose.R @ centre + pose.t + e[3:] - R @ centre).matrix)
        return kneereg.render_drr(vol, np.stack(out), proj)

    ours = render_drr_jacobian(vol, pose, proj, centre)
    t_ours = median_time(lambda: render_drr_jacobian(vol, pose, proj, centre))
    t_probes = median_time(probes)
    subject, drr, rt_inv = to_nanodrr(vol, pose, proj)
    ref = pose_jacobian(subject, drr, pose, centre, n_samples=a.samples)
    t_peer = median_time(lambda: pose_jacobian(subject, drr, pose, centre, n_samples=a.samples))
    weights = torch.rand(proj.shape)

    def grad() -> None:
        r = pose_to_nanodrr(pose).requires_grad_(True)
        (drr(subject, r, n_samples=a.samples)[0, 0] * weights).sum().backward()

    t_grad = median_time(grad)
    err = [float(np.abs(ours[k] - ref[k]).sum() / np.abs(ref[k]).sum()) for k in range(6)]
    lines = [
        "# The DRR's pose derivative: kneereg vs nanodrr (`benchmarks/drr_jacobian.py`)", "",
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs visible, {a.threads} thread(s), torch {torch.__version__}; "
        f"femur of make_knee(0) at 1 mm, cropped to {vol.shape}, AP at 700 mm, 128 x 128 detector; medians of {a.repeats} runs; "
        f"1-min load average {os.getloadavg()[0]:.1f} at the end.", "",
        "| method | what it gives | median (ms) | nanodrr Jacobian / this |",
        "|---|---|---|---|",
        f"| kneereg `render_drr_jacobian` (closed-form slice march) | 6 x H x W Jacobian | {1e3 * t_ours:.2f} | {t_peer / t_ours:.0f}x |",
        f"| kneereg, 12 central-difference probe DRRs (Siddon) | the same by differences | {1e3 * t_probes:.2f} | {t_peer / t_probes:.0f}x |",
        f"| nanodrr `torch.func.jacfwd`, {a.samples} samples/ray | 6 x H x W Jacobian | {1e3 * t_peer:.1f} | 1x |",
        f"| nanodrr forward + backward of a scalar loss | one 6-vector gradient | {1e3 * t_grad:.1f} | {t_peer / t_grad:.1f}x |",
        "",
        "Relative L1 of kneereg's Jacobian from nanodrr's, per parameter (rotations x, y, z; translations x, y, z): "
        + ", ".join(f"{e:.3f}" for e in err) + " (the slice march's bilinear planes against nanodrr's trilinear samples).",
    ]
    text = "\n".join(lines) + "\n"
    Path(a.md).parent.mkdir(parents=True, exist_ok=True)
    Path(a.md).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
