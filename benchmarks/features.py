"""The refinement's similarity features: the compiled core's fused kernel vs numpy / OpenCV.

    python benchmarks/features.py [--threads 2] [--register 2] [--out benchmarks/results/features.md]

One process, same input: batches of 15 DRRs (the size of one Levenberg-Marquardt
Jacobian batch) of held-out LLP26 subject 4's femur at poses around a training-range
pose, on the three pyramid grids of the 128 x 128 detector (32, 64, 128 px), the mask a
30 mm region around the silhouette, local gradient NCC with the registrar's windows
(6 / 3 / 1.5 px), a 0.5 px feature blur and the detector's 1 px PSF (of photon counts):

* kneereg: ``_Features(..., compiled=True)``, ``_core.similarity_features``;
* peer: the same features in numpy / OpenCV (the previous implementation, float32
  filters), :class:`kneereg.similarity._Features` with ``compiled=False``.

Prints ms per batch and the ratio, and the largest difference of similarities.
``--register N`` also times whole femur registrations (``--refine`` as the CLI runs it,
realistic radiographs, one and two views, N poses) with the two feature paths in
alternating arms of this process, and prints their medians, verdicts and mTRE.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _median_ms(fn, n: int) -> float:
    import numpy as np

    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeat", type=int, default=30)
    p.add_argument("--register", type=int, default=0, help="poses of the registration A/B (0: skip)")
    p.add_argument("--out", default=str(HERE / "results" / "features.md"))
    a = p.parse_args(argv)
    for var in ("RAYON_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(a.threads)
    import cv2
    import numpy as np

    cv2.setNumThreads(a.threads)
    import kneereg
    from kneereg import similarity as sim
    from kneereg.io.ct import hu_to_mu
    from kneereg.phantom.llp26 import make_llp26_knee
    from kneereg.refine import _roi
    from kneereg.register import Registrar, default_model_path

    knee = make_llp26_knee(4, spacing=1.0, seed=4)
    reg = Registrar(default_model_path("femur"), refine=True, refine_options={"psf_px": 1.0})
    ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    rng = np.random.default_rng(21)
    truth = kneereg.sample_training_pose(rng, sod=700.0)
    poses = np.stack([(kneereg.Pose.from_axis_angle(rng.normal(0, 0.02, 3), rng.normal(0, 1.0, 3)) @ truth).matrix for _ in range(16)])
    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)  # the whole knee, in CT coordinates
    whole_poses = poses @ ct.bone.ct_to_bone
    lines = [f"# Similarity features: compiled core vs numpy / OpenCV (`benchmarks/features.py`)", "",
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {a.threads} threads each, "
             f"load average {os.getloadavg()[0]:.1f}; a batch of 15 DRRs of held-out LLP26-4's whole knee around a femur pose, "
             "lgradncc, 0.5 px blur, 1 px PSF of counts, 30 mm ROI; median of "
             f"{a.repeat}.", "", "| grid | local window (px) | numpy / OpenCV ms | kneereg ms | ratio | max similarity difference |", "|---|---|---|---|---|---|"]
    for f, lsig in ((0.25, 6.0), (0.5, 3.0), (1.0, 1.5)):
        proj = kneereg.Projector().scaled(f)
        drr = np.asarray(kneereg.render_drr(whole, whole_poses, proj), dtype=np.float64)
        mask = _roi(np.asarray(kneereg.render_drr(ct.bone.volume, kneereg.Pose.from_matrix(poses[0]), proj)), proj, 30.0)
        ref = sim._Features("lgradncc", mask, 0.5, 1.0, lsig, dtype=np.float32)
        fast = sim._Features("lgradncc", mask, 0.5, 1.0, lsig, compiled=True)
        target = drr[0:1]
        batch = drr[1:]
        t_ref = _median_ms(lambda: ref(batch, psf=1.0), a.repeat)
        t_fast = _median_ms(lambda: fast(batch, psf=1.0), a.repeat)
        exact = sim._Features("lgradncc", mask, 0.5, 1.0, lsig)
        zt = exact(target)[0][0]
        diff = max(float(np.abs(g(batch, psf=1.0)[0] @ zt - exact(batch, psf=1.0)[0] @ zt).max()) for g in (ref, fast))
        lines.append(f"| {proj.shape[0]} x {proj.shape[1]} | {lsig:g} | {t_ref:.2f} | {t_fast:.2f} | {t_ref / t_fast:.1f}x | {diff:.1e} |")
        print(lines[-1], flush=True)
    if a.register:
        lines += _register_ab(a.register, knee, reg, ct, sim, hu_to_mu)
    Path(a.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def _register_ab(n: int, knee, reg, ct, sim, hu_to_mu) -> list[str]:
    """Whole femur registrations with the two feature paths in alternating arms."""
    import numpy as np

    import kneereg
    from kneereg.capture import realistic_radiograph
    from kneereg.geometry import rotation_matrix

    compiled_call = sim._Features.__call__

    def numpy_call(self, imgs, psf=0.0, psf_counts=True):
        was = self.compiled, self.dtype
        self.compiled, self.dtype = False, np.float32
        try:
            return compiled_call(self, imgs, psf, psf_counts)
        finally:
            self.compiled, self.dtype = was

    whole = kneereg.Volume(hu_to_mu(knee.hu), knee.spacing, knee.origin)
    proj = kneereg.Projector()
    rng = np.random.default_rng(22)
    rows: dict[tuple[str, int], list] = {}
    for k in range(n):
        truth = kneereg.sample_training_pose(rng, sod=700.0)
        views = [truth, kneereg.Pose(truth.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), truth.t)]
        rel = [(views[1] @ truth.inverse()).matrix]
        imgs = [realistic_radiograph(whole, kneereg.Pose.from_matrix(p.matrix @ ct.bone.ct_to_bone), proj, np.random.default_rng([22, k, j])) for j, p in enumerate(views)]
        pts = ct.points[:500]
        for nv in (1, 2):
            arms = [("kneereg", compiled_call), ("numpy", numpy_call)]
            for name, call in arms if k % 2 == 0 else arms[::-1]:
                sim._Features.__call__ = call
                t = time.perf_counter()
                out = reg.register(imgs[:nv], [proj] * nv, ct, view_poses=rel[: nv - 1] or None)
                wall = time.perf_counter() - t
                sim._Features.__call__ = compiled_call
                err = float("nan") if out.pose is None else float(np.linalg.norm(out.pose.apply(pts) - truth.apply(pts), axis=1).mean())
                rows.setdefault((name, nv), []).append((wall, out.success, err))
                print(f"pose {k} {nv}v {name}: {wall:.1f} s, success {out.success}, mTRE {err:.2f} mm", flush=True)
    out = ["", f"Whole femur registrations (`--register {n}`): held-out LLP26-4, realistic radiographs (psf 1 px), "
           "the two feature paths in alternating arms of one process.", "",
           "| views | features | median s | verified | mTRE per pose (mm) |", "|---|---|---|---|---|"]
    for nv in (1, 2):
        for name in ("numpy", "kneereg"):
            r = rows[(name, nv)]
            out.append(f"| {nv} | {name} | {np.median([x[0] for x in r]):.1f} | {sum(x[1] for x in r)}/{len(r)} | {', '.join(f'{x[2]:.2f}' for x in r)} |")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
