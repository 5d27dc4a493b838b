"""DRR rendering: kneereg (Siddon, trilinear) vs DiffDRR 0.6.1 (Siddon, CPU).

    python benchmarks/drr.py [--threads 1 2] [--repeat-diffdrr 5] [--repeat-kneereg 30]

For each thread count a worker process (``RAYON_NUM_THREADS``, ``OMP_NUM_THREADS`` and
``torch.set_num_threads`` all set to it before anything is imported) renders, in that
one process, the same volumes and poses with both libraries:

* ``bone``: a ~128^3, 1 mm bone-like volume (``kneereg.phantom.make_knee`` when it
  exists, otherwise a procedural femur-like shaft + condyles with a cortical shell),
  AP view at 700 mm, paper detector (sdd 1000 mm, 204.8 mm field: 128 px x 1.6 mm,
  256 px x 0.8 mm);
* ``chest``: DiffDRR's bundled chest CT (512x512x133, 0.70x0.70x2.5 mm, the file
  ``diffdrr/data/cxr.nii.gz`` that ``diffdrr.data.load_example_ct`` reads), loaded with
  ``kneereg.io.ct.load_ct``; AP view centred on the volume, sdd 1000 mm, 512 mm field
  (128 px x 4 mm, 256 px x 2 mm) so the whole chest is in view.

DiffDRR gets the identical array, affine and geometry through
``kneereg.baselines.diffdrr.to_diffdrr``; the worker checks the two Siddon images agree
(relative L2) so the timed work is the same work. The two are timed in alternating
blocks (:func:`_interleaved`), since a shared machine's speed drifts over tens of
seconds. Medians are printed, with the ratio DiffDRR / kneereg, and written to
``benchmarks/results/drr.md``.

Voxel steps: for Siddon, the number of voxels each ray crosses inside the box (1 + the
voxel-plane crossings strictly inside the box), counted exactly in numpy on every 4th
row and column of the detector and scaled to all rays; for trilinear, the number of
samples (chord length / step). ``steps/s = steps / median time``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------- volumes
def bone_volume():
    """A ~128^3 1 mm attenuation grid shaped like a distal femur (or the phantom knee)."""
    import kneereg

    try:  # the procedural cohort, once it exists
        from kneereg.phantom import make_knee  # type: ignore[attr-defined]

        return make_knee(seed=0, shape=(128, 128, 128), spacing=1.0), "kneereg.phantom.make_knee"
    except Exception:
        pass
    n = 128
    c = np.arange(n, dtype=np.float32) - (n - 1) / 2
    x, y, z = np.meshgrid(c, c, c, indexing="ij", sparse=True)  # mm, axes ML, PA, IS
    rng = np.random.default_rng(0)
    # shaft: an elliptic cylinder along z whose radius grows towards the condyles (z < 0)
    r_shaft = 14.0 + 10.0 / (1.0 + np.exp((z + 20.0) / 8.0))
    shaft = np.sqrt((x / 1.1) ** 2 + (y - 4.0) ** 2) - r_shaft
    # condyles: two ellipsoids at the distal end
    cond = np.minimum(
        np.sqrt(((x - 18) / 20) ** 2 + ((y + 2) / 26) ** 2 + ((z + 42) / 20) ** 2),
        np.sqrt(((x + 18) / 20) ** 2 + ((y + 2) / 26) ** 2 + ((z + 42) / 20) ** 2),
    )
    sdf = np.minimum(shaft, (cond - 1.0) * 20.0)  # < 0 inside, ~mm
    sdf = np.where(z > 56, np.maximum(sdf, z - 56), sdf)  # cut the shaft
    # low-frequency bumps so the surface is not a quadric
    bumps = sum(
        a * np.sin(kx * x + ph) * np.sin(ky * y + ph * 2) * np.sin(kz * z + ph * 3)
        for a, kx, ky, kz, ph in zip(rng.uniform(0.5, 1.5, 4), *rng.uniform(0.05, 0.15, (3, 4)), rng.uniform(0, 6, 4))
    )
    sdf = sdf + bumps
    cortical = (sdf < 0) & (sdf > -3.0)
    marrow = sdf <= -3.0
    soft = np.sqrt(x**2 + (y - 2) ** 2) < 55.0  # soft-tissue cylinder around the bone
    mu = np.where(soft, 0.02, 0.0) + np.where(cortical, 0.04, 0.0) + np.where(marrow, 0.01, 0.0)
    return kneereg.Volume(np.ascontiguousarray(mu, dtype=np.float32), spacing=1.0), "procedural femur-like blob"


def chest_volume():
    import diffdrr
    from kneereg.io.ct import load_ct

    path = Path(diffdrr.__file__).resolve().parent / "data" / "cxr.nii.gz"
    return load_ct(path).volume(), str(path)


def centred_view(volume, azimuth_deg: float, sod: float):
    """The canonical view with the volume's centre (not the bone origin) at depth ``sod``."""
    import kneereg

    return kneereg.Pose.canonical_view(azimuth_deg, sod) @ kneereg.Pose(np.eye(3), -volume.centre)


# --------------------------------------------------------------------------- step counts
def count_steps(volume, pose, projector, method: str, step: float | None, stride: int = 4) -> float:
    """Estimated voxel steps (Siddon) or samples (trilinear) of one DRR, see module doc."""
    h, w = projector.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    cu, cv = projector.principal_point
    du, dv = projector.pixel_spacing
    det = np.stack([(u.ravel() - cu) * du, (v.ravel() - cv) * dv, np.full(u.size, projector.sdd)], 1)
    inv = pose.inverse()
    src, det = inv.t, inv.apply(det)  # bone frame, mm
    # boundary coordinates: the box is [0, n] per axis, voxel planes at the integers
    n = np.asarray(volume.shape, dtype=np.float64)
    s = (src - volume.origin) / volume.spacing + 0.5  # (3,)
    d = (det - volume.origin) / volume.spacing + 0.5 - s  # (R, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (0.0 - s) / d, (n - s) / d
    tmin = np.max(np.where(np.isfinite(t0), np.minimum(t0, t1), -np.inf), axis=1).clip(0, 1)
    tmax = np.min(np.where(np.isfinite(t0), np.maximum(t0, t1), np.inf), axis=1).clip(0, 1)
    hit = tmax > tmin
    if method == "siddon":
        a = np.clip(s + tmin[:, None] * d, 0, n)[hit]
        b = np.clip(s + tmax[:, None] * d, 0, n)[hit]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        crossings = np.clip(np.ceil(hi) - np.floor(lo) - 1, 0, None).sum(1)  # integers strictly inside (lo, hi)
        per_ray = crossings + 1
    else:
        if step is None:
            step = float(np.min(volume.spacing)) / 2
        chord = (tmax - tmin)[hit] * np.linalg.norm(d[hit] * volume.spacing, axis=1)  # mm
        per_ray = np.ceil(chord / step)
    return float(per_ray.sum()) * (h * w) / u.size


# --------------------------------------------------------------------------- worker
def _interleaved(peer, ours: dict, peer_repeat: int, blocks: int = 3, warmup: int = 2) -> tuple[list[float], dict[str, list[float]]]:
    """Times of ``peer()`` and of each of ours, taken in alternating blocks: ``blocks``
    times, the peer ``peer_repeat / blocks`` times, then each ``ours[name] = (fn, k)``
    ``warmup`` untimed + ``k / blocks`` timed times. On a shared machine the speed
    drifts over tens of seconds (other tenants, memory bandwidth), so both sides of a
    ratio are sampled across the same stretch; within a block each library reaches
    its own steady state (right after a DiffDRR render, which allocates and frees
    gigabytes, the next few renders of anything run slower)."""
    t_peer: list[float] = []
    t_ours: dict[str, list[float]] = {name: [] for name in ours}
    peer()
    for b in range(blocks):
        for _ in range(peer_repeat * (b + 1) // blocks - peer_repeat * b // blocks):
            t = time.perf_counter()
            peer()
            t_peer.append(time.perf_counter() - t)
        for name, (fn, k) in ours.items():
            for i in range(warmup + k * (b + 1) // blocks - k * b // blocks):
                t = time.perf_counter()
                fn()
                if i >= warmup:
                    t_ours[name].append(time.perf_counter() - t)
    return t_peer, t_ours


def worker(threads: int, repeat_diffdrr: int, repeat_kneereg: int, sizes: list[int]) -> list[dict]:
    import torch

    torch.set_num_threads(threads)
    import diffdrr.data

    import kneereg
    from kneereg.baselines.diffdrr import render, to_diffdrr

    # the bundled CT must load offline through DiffDRR's own loader as well
    subject = diffdrr.data.load_example_ct()
    assert tuple(subject.density.shape[1:]) == (512, 512, 133), subject.density.shape

    bone, bone_src = bone_volume()
    chest, chest_src = chest_volume()
    cases = [
        ("bone", bone, bone_src, kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(128, 128))),
        ("chest", chest, chest_src, kneereg.Projector(sdd=1000.0, pixel_spacing=(4.0, 4.0), shape=(128, 128))),
    ]
    rows = []
    for name, vol, src, base in cases:
        pose = centred_view(vol, 0.0, 700.0)
        for size in sizes:
            proj = base.scaled(size / base.shape[0])
            drr, pose_rt = to_diffdrr(vol, pose, proj, renderer="siddon")
            ref = render(drr, pose_rt)[0]
            # Siddon is the compared method; trilinear (no DiffDRR counterpart) is timed less
            counts = {"siddon": repeat_kneereg, "trilinear": 3}
            ours = {m: (lambda m=m: kneereg.render_drr(vol, pose, proj, method=m), k) for m, k in counts.items()}
            t_peer, t_ours = _interleaved(lambda: render(drr, pose_rt), ours, repeat_diffdrr)
            del drr
            t_diff, t_diff_min = float(np.median(t_peer)), float(np.min(t_peer))
            for method in ("siddon", "trilinear"):
                img = kneereg.render_drr(vol, pose, proj, method=method)
                rel = float(np.linalg.norm(img - ref) / np.linalg.norm(ref))
                t_k, t_k_min = float(np.median(t_ours[method])), float(np.min(t_ours[method]))
                steps = count_steps(vol, pose, proj, method, None)
                rows.append(
                    dict(
                        volume=name, source=src, shape=list(vol.shape), spacing=[round(float(s), 4) for s in vol.spacing],
                        image=f"{size}x{size}", method=method, threads=threads, t_kneereg=t_k, t_diffdrr=t_diff,
                        ratio=t_diff / t_k, t_kneereg_min=t_k_min, t_diffdrr_min=t_diff_min,
                        ratio_min=t_diff_min / t_k_min, steps=steps, steps_per_s=steps / t_k, rel_l2_vs_diffdrr=rel,
                    )
                )
                print(f"[{threads} thr] {name} {size}^2 {method}: kneereg {t_k * 1e3:.2f} ms, DiffDRR {t_diff:.3f} s, "
                      f"x{t_diff / t_k:.0f}, rel L2 vs DiffDRR {rel:.1e}", file=sys.stderr, flush=True)
    return rows


# --------------------------------------------------------------------------- report
def table(rows: list[dict]) -> str:
    cols = ["volume", "image", "threads", "kneereg method", "kneereg median (ms)", "DiffDRR Siddon median (s)",
            "DiffDRR / kneereg (medians)", "(minima)", "voxel steps per DRR", "kneereg steps/s", "rel. L2 vs DiffDRR"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] * len(cols)) + "|"]
    for r in rows:
        cells = [
            f"{r['volume']} {tuple(r['shape'])}", r["image"], str(r["threads"]), r["method"],
            f"{r['t_kneereg'] * 1e3:.2f}", f"{r['t_diffdrr']:.3f}", f"{r['ratio']:.0f}x", f"{r['ratio_min']:.0f}x",
            f"{r['steps'] / 1e6:.2f} M", f"{r['steps_per_s'] / 1e6:.0f} M", f"{r['rel_l2_vs_diffdrr']:.1e}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat-diffdrr", type=int, default=5)
    ap.add_argument("--repeat-kneereg", type=int, default=30)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--out", type=Path, default=HERE / "results" / "drr.md")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker is not None:
        rows = worker(args.worker, args.repeat_diffdrr, args.repeat_kneereg, args.sizes)
        print(json.dumps(rows))
        return

    load_before = os.getloadavg()[0]
    rows = []
    for n in args.threads:
        # thread pools read these once, at first use: set them before the worker imports anything
        env = dict(os.environ, RAYON_NUM_THREADS=str(n), OMP_NUM_THREADS=str(n), MKL_NUM_THREADS=str(n),
                   OPENBLAS_NUM_THREADS=str(n))
        cmd = [sys.executable, __file__, "--worker", str(n), "--repeat-diffdrr", str(args.repeat_diffdrr),
               "--repeat-kneereg", str(args.repeat_kneereg), "--sizes", *map(str, args.sizes)]
        out = subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout
        rows += json.loads(out.strip().splitlines()[-1])

    import diffdrr
    import torch

    import kneereg

    md = "\n".join(
        [
            "# DRR benchmark: kneereg vs DiffDRR",
            "",
            f"`python benchmarks/drr.py` on {platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs, "
            f"kneereg {kneereg.__version__}, DiffDRR {diffdrr.__version__}, torch {torch.__version__} (CPU); "
            f"medians of {args.repeat_kneereg} kneereg Siddon (3 trilinear) / {args.repeat_diffdrr} DiffDRR renders, "
            "taken in three alternating blocks (DiffDRR renders, then a warm-up and kneereg renders) so both sides of a "
            "ratio sample the same stretch of a shared machine's drifting speed; "
            "both libraries render the same array, affine and pose in one process at the same thread count. "
            "The DiffDRR column is its Siddon renderer (the same time is repeated on the kneereg siddon and trilinear rows). "
            "Voxel steps: voxels crossed per ray (Siddon) or samples per ray (trilinear, step = half the finest spacing), "
            "summed over rays. Volume sources: " + "; ".join(sorted({f"{r['volume']}: {r['source']}" for r in rows})) + ". "
            f"1-min load average before / after: {load_before:.1f} / {os.getloadavg()[0]:.1f} "
            "(above the thread count, other processes shared the cores and the times are inflated).",
            "",
            table(rows),
            "",
        ]
    )
    print(md)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md)


if __name__ == "__main__":
    main()
