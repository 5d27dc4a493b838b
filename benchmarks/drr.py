"""DRR rendering: kneereg (Siddon, trilinear, slices, slabs) vs DiffDRR 0.6.1 (Siddon) and nanodrr 0.1.7 (trilinear), CPU.

    python benchmarks/drr.py [--threads 1 2] [--peers diffdrr nanodrr] [--repeat-diffdrr 5]
                             [--repeat-nanodrr 10] [--repeat-kneereg 30]

For each thread count a worker process (``RAYON_NUM_THREADS``, ``OMP_NUM_THREADS`` and
``torch.set_num_threads`` all set to it before anything is imported) renders, in that
one process, the same volumes and poses with both libraries:

* ``bone``: a 128^3, 1 mm block of knee CT content (a procedural knee with all its
  tissue, ``kneereg.phantom.make_knee(0)``; the DiffDRR rows below were measured on an
  earlier smooth femur-like blob, which is the fallback), AP view at 700 mm, paper detector (sdd 1000 mm, 204.8 mm field: 128 px x 1.6 mm,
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

nanodrr (``kneereg.baselines.nanodrr.to_nanodrr``) runs in the same worker on the same
volumes, poses and thread count, at matched accuracy (issue #21): its reference is its
own converged image (1024 samples/ray); nanodrr gets the fewest samples/ray of
``NANODRR_SAMPLES`` within rel. L1 ``MATCH_L1`` (5e-3) of it, and kneereg's trilinear
march the largest step of ``STEP_FACTORS`` x finest spacing within the same tolerance of
the same reference (each scan stops at its first miss, so a lucky coarse setting past a
failing finer one is not taken); kneereg's slice march (the same interpolant sampled on
every k-th voxel-centre plane of each ray's dominant axis, four gathers a sample instead
of eight) likewise the most planes per sample of ``SLICE_PLANES``, and its slab march
(the slice march on the volume's slab stack, pre-averaged along each axis over the
planes a sample stands for; the stack is built once per volume and step, like nanodrr's
``Subject``, and its build time is reported beside the render times, not in them) the
most of ``SLAB_PLANES``. kneereg's Siddon image is compared too and timed
where it is within tolerance. ``--peers nanodrr`` runs only this part and rewrites only
its section of the results file; ``--azimuth A`` turns its view A degrees about the
volume's axis 2 (its own section): the slab march's error grows with the rays' tilt
from the volume's axes, so its lead is smallest at 45 degrees.

Voxel steps: for Siddon, the number of voxels each ray crosses inside the box (1 + the
voxel-plane crossings strictly inside the box), counted exactly in numpy on every 4th
row and column of the detector and scaled to all rays; for trilinear, the number of
samples (chord length / step); for slices and slabs, the planes crossed / k (+1 per ray). ``steps/s = steps / median time``.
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
    """A 128^3 1 mm block of real-looking knee CT content: a procedural knee with all its
    tissue (``kneereg.phantom.make_knee(0)``: cortical shell, trabecular texture, marrow,
    muscle, fat, skin) centred on the joint; a smooth femur-like blob if that fails."""
    import kneereg

    try:
        from kneereg.io.ct import hu_to_mu
        from kneereg.phantom import make_knee

        k = make_knee(0, spacing=1.0)
        c = np.round(np.argwhere(k.labels > 0).mean(0)).astype(int)  # the bones' centroid
        lo = np.clip(c - 64, 0, np.maximum(np.asarray(k.hu.shape) - 128, 0))
        block = hu_to_mu(k.hu[lo[0] : lo[0] + 128, lo[1] : lo[1] + 128, lo[2] : lo[2] + 128])
        return kneereg.Volume(np.ascontiguousarray(block), spacing=1.0), "kneereg.phantom.make_knee(0): all tissue, 128^3 block at the bones' centroid"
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
def count_steps(volume, pose, projector, method: str, step: float | None, stride: int = 4, margin: float = 0.0) -> float:
    """Estimated voxel steps (Siddon) or samples (trilinear) of one DRR, see module doc;
    ``method="rays"``: the rays that cross the box grown by ``margin`` voxels per face."""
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
        t0, t1 = (-margin - s) / d, (n + margin - s) / d
    tmin = np.max(np.where(np.isfinite(t0), np.minimum(t0, t1), -np.inf), axis=1).clip(0, 1)
    tmax = np.min(np.where(np.isfinite(t0), np.maximum(t0, t1), np.inf), axis=1).clip(0, 1)
    hit = tmax > tmin
    if method == "rays":
        return float(hit.sum()) * (h * w) / u.size
    if method in ("slices", "slabs"):  # samples on every k-th plane of each ray's dominant axis
        m = np.argmax(np.abs(d[hit]), axis=1)
        k = np.maximum(1, np.round(step / volume.spacing[m]))
        planes = (tmax - tmin)[hit] * np.abs(d[hit][np.arange(len(m)), m])
        return float(np.ceil(planes / k).sum() + hit.sum()) * (h * w) / u.size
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


def cases():
    """``(name, volume, source, base projector)`` of the benchmark volumes (module doc)."""
    import kneereg

    bone, bone_src = bone_volume()
    chest, chest_src = chest_volume()
    return [
        ("bone", bone, bone_src, kneereg.Projector(sdd=1000.0, pixel_spacing=(1.6, 1.6), shape=(128, 128))),
        ("chest", chest, chest_src, kneereg.Projector(sdd=1000.0, pixel_spacing=(4.0, 4.0), shape=(128, 128))),
    ]


def worker(threads: int, repeat_diffdrr: int, repeat_nanodrr: int, repeat_kneereg: int, sizes: list[int],
           peers: list[str], azimuth: float = 0.0) -> list[dict]:
    import torch

    torch.set_num_threads(threads)
    all_cases = cases()
    rows = []
    if "diffdrr" in peers:
        rows += worker_diffdrr(threads, repeat_diffdrr, repeat_kneereg, sizes, all_cases)
    if "nanodrr" in peers:
        rows += worker_nanodrr(threads, repeat_nanodrr, repeat_kneereg, sizes, all_cases, azimuth)
    return rows


def worker_diffdrr(threads: int, repeat_diffdrr: int, repeat_kneereg: int, sizes: list[int], cases: list) -> list[dict]:
    import diffdrr.data

    import kneereg
    from kneereg.baselines.diffdrr import render, to_diffdrr

    # the bundled CT must load offline through DiffDRR's own loader as well
    subject = diffdrr.data.load_example_ct()
    assert tuple(subject.density.shape[1:]) == (512, 512, 133), subject.density.shape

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
                        peer="diffdrr", volume=name, source=src, shape=list(vol.shape), spacing=[round(float(s), 4) for s in vol.spacing],
                        image=f"{size}x{size}", method=method, threads=threads, t_kneereg=t_k, t_diffdrr=t_diff,
                        ratio=t_diff / t_k, t_kneereg_min=t_k_min, t_diffdrr_min=t_diff_min,
                        ratio_min=t_diff_min / t_k_min, steps=steps, steps_per_s=steps / t_k, rel_l2_vs_diffdrr=rel,
                    )
                )
                print(f"[{threads} thr] {name} {size}^2 {method}: kneereg {t_k * 1e3:.2f} ms, DiffDRR {t_diff:.3f} s, "
                      f"x{t_diff / t_k:.0f}, rel L2 vs DiffDRR {rel:.1e}", file=sys.stderr, flush=True)
    return rows


#: matched-accuracy protocol against nanodrr (issue #21), see module doc
MATCH_L1 = 5e-3
NANODRR_REF_SAMPLES = 1024
NANODRR_SAMPLES = (16, 32, 64, 128, 256, 512)
STEP_FACTORS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0)  # x finest spacing, fine -> coarse
SLICE_PLANES = (1, 2, 3, 4, 5, 6, 8)  # slices: a sample every k planes (step k x finest spacing)
SLAB_PLANES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32)  # slabs: the same, on the slab stack


def rel_l1(img: np.ndarray, ref: np.ndarray) -> float:
    return float(np.abs(img - ref).sum() / np.abs(ref).sum())


def worker_nanodrr(threads: int, repeat_nanodrr: int, repeat_kneereg: int, sizes: list[int], cases: list,
                   azimuth: float = 0.0) -> list[dict]:
    import kneereg
    from kneereg.baselines.nanodrr import render, to_nanodrr
    from kneereg.drr import view_directions

    rows = []
    for name, vol, src, base in cases:
        pose = centred_view(vol, azimuth, 700.0)
        h = float(np.min(vol.spacing))
        for size in sizes:
            proj = base.scaled(size / base.shape[0])
            subject, drr, rt_inv = to_nanodrr(vol, pose, proj)
            ref = render(subject, drr, rt_inv, NANODRR_REF_SAMPLES)[0]
            # nanodrr: fewest samples/ray, scanning down from the most, stopping at the first miss
            n_samples, err_n = NANODRR_REF_SAMPLES, 0.0
            for n in sorted(NANODRR_SAMPLES, reverse=True):
                e = rel_l1(render(subject, drr, rt_inv, n)[0], ref)
                if e > MATCH_L1:
                    break
                n_samples, err_n = n, e
            # kneereg trilinear: largest step, scanning up from the finest, stopping at the first miss
            step, err_k = None, None
            for f in STEP_FACTORS:
                e = rel_l1(kneereg.render_drr(vol, pose, proj, method="trilinear", step=f * h), ref)
                if e > MATCH_L1:
                    break
                step, err_k = f * h, e
            assert step is not None, f"{name} {size}: no kneereg trilinear step within {MATCH_L1} of nanodrr"
            settings = {"trilinear": (step, err_k)}
            # kneereg slices: the most planes per sample (of the dominant axis), same scan
            for k in SLICE_PLANES:
                e = rel_l1(kneereg.render_drr(vol, pose, proj, method="slices", step=k * h), ref)
                if e > MATCH_L1:
                    break
                settings["slices"] = (k * h, e)
            for k in SLAB_PLANES:
                e = rel_l1(kneereg.render_drr(vol, pose, proj, method="slabs", step=k * h), ref)
                if e > MATCH_L1:
                    break
                settings["slabs"] = (k * h, e)
            t_stack = None
            if "slabs" in settings:  # the one-off stack build (for this view's direction), on a fresh copy
                fresh = kneereg.Volume(vol.data, vol.spacing, vol.origin)
                t0 = time.perf_counter()
                fresh.slab_stack(settings["slabs"][0], view_directions(pose, proj))
                t_stack = time.perf_counter() - t0
                del fresh
            err_s = rel_l1(kneereg.render_drr(vol, pose, proj, method="siddon"), ref)
            if err_s <= MATCH_L1:
                settings["siddon"] = (None, err_s)
            ours = {
                m: (lambda m=m, st=st: kneereg.render_drr(vol, pose, proj, method=m, step=st), repeat_kneereg)
                for m, (st, _) in settings.items()
            }
            t_peer, t_ours = _interleaved(lambda: render(subject, drr, rt_inv, n_samples), ours, repeat_nanodrr)
            t_nano, t_nano_min = float(np.median(t_peer)), float(np.min(t_peer))
            nano_samples = n_samples * count_steps(vol, pose, proj, "rays", None, margin=0.5)  # support [-1, n]
            for method, (st, err) in settings.items():
                t_k, t_k_min = float(np.median(t_ours[method])), float(np.min(t_ours[method]))
                rows.append(
                    dict(
                        peer="nanodrr", volume=name, source=src, shape=list(vol.shape),
                        spacing=[round(float(s), 4) for s in vol.spacing], image=f"{size}x{size}", method=method,
                        step=st, threads=threads, n_samples=n_samples, rel_l1_nanodrr=err_n, rel_l1_kneereg=err,
                        rel_l1_siddon=err_s, t_kneereg=t_k, t_nanodrr=t_nano, ratio=t_nano / t_k,
                        t_kneereg_min=t_k_min, t_nanodrr_min=t_nano_min, ratio_min=t_nano_min / t_k_min,
                        samples_nanodrr=nano_samples, steps=count_steps(vol, pose, proj, method, st),
                        t_stack=t_stack if method == "slabs" else None,
                    )
                )
                what = method if st is None else f"{method} step {st:.3g} mm"
                print(f"[{threads} thr] {name} {size}^2: nanodrr {n_samples} samples/ray {t_nano * 1e3:.1f} ms "
                      f"(L1 {err_n:.1e}), kneereg {what} {t_k * 1e3:.2f} ms (L1 {err:.1e}), "
                      f"nanodrr / kneereg x{t_nano / t_k:.1f}", file=sys.stderr, flush=True)
            del subject, drr
    return rows


# --------------------------------------------------------------------------- report
def table_nanodrr(rows: list[dict]) -> str:
    cols = ["volume", "image", "threads", "nanodrr samples/ray", "nanodrr rel. L1", "nanodrr median (ms)",
            "kneereg method", "kneereg rel. L1", "kneereg median (ms)", "nanodrr / kneereg (medians)", "(minima)",
            "samples per DRR nanodrr / kneereg", "kneereg Siddon rel. L1"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] * len(cols)) + "|"]
    for r in rows:
        method = r["method"] if r["step"] is None else f"{r['method']}, step {r['step']:.3g} mm"
        if r.get("t_stack") is not None:
            method += f" (stack built once: {r['t_stack'] * 1e3:.0f} ms)"
        steps = "-" if r["method"] == "siddon" else f"{r['samples_nanodrr'] / 1e6:.2f} M / {r['steps'] / 1e6:.2f} M"
        cells = [
            f"{r['volume']} {tuple(r['shape'])}", r["image"], str(r["threads"]), str(r["n_samples"]),
            f"{r['rel_l1_nanodrr']:.1e}", f"{r['t_nanodrr'] * 1e3:.1f}", method, f"{r['rel_l1_kneereg']:.1e}",
            f"{r['t_kneereg'] * 1e3:.2f}", f"{r['ratio']:.1f}x", f"{r['ratio_min']:.1f}x", steps,
            f"{r['rel_l1_siddon']:.1e}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def merge_sections(old: str, title: str, sections: dict[str, str]) -> str:
    """``title`` + the ``## `` sections of ``old``, those named in ``sections`` replaced
    (new ones appended): rerunning one peer keeps the other peer's rows."""
    parts: dict[str, str] = {}
    for chunk in ("\n" + old).split("\n## ")[1:]:
        head, _, body = chunk.partition("\n")
        parts[head.strip()] = body.strip("\n")
    parts.update(sections)
    return "\n\n".join([title] + [f"## {h}\n\n{b}" for h, b in parts.items()]) + "\n"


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
    ap.add_argument("--peers", nargs="+", choices=["diffdrr", "nanodrr"], default=["diffdrr", "nanodrr"])
    ap.add_argument("--repeat-diffdrr", type=int, default=5)
    ap.add_argument("--repeat-nanodrr", type=int, default=10)
    ap.add_argument("--repeat-kneereg", type=int, default=30)
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--azimuth", type=float, default=0.0,
                    help="nanodrr part: the view's azimuth about the volume's axis 2 (deg; 0 = AP); off 0 it gets its own section")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "drr.md")
    ap.add_argument("--note", default="", help="a sentence on the machine's state, added to the results text")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.worker is not None:
        rows = worker(args.worker, args.repeat_diffdrr, args.repeat_nanodrr, args.repeat_kneereg, args.sizes, args.peers, args.azimuth)
        print(json.dumps(rows))
        return

    load_before = os.getloadavg()[0]
    rows = []
    for n in args.threads:
        # thread pools read these once, at first use: set them before the worker imports anything
        env = dict(os.environ, RAYON_NUM_THREADS=str(n), OMP_NUM_THREADS=str(n), MKL_NUM_THREADS=str(n),
                   OPENBLAS_NUM_THREADS=str(n))
        cmd = [sys.executable, __file__, "--worker", str(n), "--repeat-diffdrr", str(args.repeat_diffdrr),
               "--repeat-nanodrr", str(args.repeat_nanodrr), "--repeat-kneereg", str(args.repeat_kneereg),
               "--sizes", *map(str, args.sizes), "--peers", *args.peers, "--azimuth", str(args.azimuth)]
        out = subprocess.run(cmd, env=env, check=True, stdout=subprocess.PIPE, text=True).stdout
        rows += json.loads(out.strip().splitlines()[-1])

    import diffdrr
    import torch

    import kneereg

    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} logical CPUs"
    load = (f"1-min load average before / after: {load_before:.1f} / {os.getloadavg()[0]:.1f} "
            "(above the thread count, other processes shared the cores and the times are inflated).")
    note = f" {args.note}" if args.note else ""
    sources = lambda rs: "; ".join(sorted({f"{r['volume']}: {r['source']}" for r in rs}))  # noqa: E731
    sections = {}
    rows_d = [r for r in rows if r["peer"] == "diffdrr"]
    if rows_d:
        sections["kneereg vs DiffDRR"] = "\n".join([
            f"`python benchmarks/drr.py` on {machine}, "
            f"kneereg {kneereg.__version__}, DiffDRR {diffdrr.__version__}, torch {torch.__version__} (CPU); "
            f"medians of {args.repeat_kneereg} kneereg Siddon (3 trilinear) / {args.repeat_diffdrr} DiffDRR renders, "
            "taken in three alternating blocks (DiffDRR renders, then a warm-up and kneereg renders) so both sides of a "
            "ratio sample the same stretch of a shared machine's drifting speed; "
            "both libraries render the same array, affine and pose in one process at the same thread count. "
            "The DiffDRR column is its Siddon renderer (the same time is repeated on the kneereg siddon and trilinear rows). "
            "Voxel steps: voxels crossed per ray (Siddon) or samples per ray (trilinear, step = half the finest spacing), "
            f"summed over rays. Volume sources: {sources(rows_d)}. {load}{note}",
            "",
            table(rows_d),
        ])
    rows_n = [r for r in rows if r["peer"] == "nanodrr"]
    if rows_n:
        import nanodrr  # noqa: F401
        from importlib.metadata import version

        title = "kneereg vs nanodrr" + (f", a view {args.azimuth:g} deg off AP" if args.azimuth else "")
        sections[title] = "\n".join([
            f"`python benchmarks/drr.py --peers nanodrr --threads {' '.join(map(str, args.threads))}"
            + (f" --azimuth {args.azimuth:g}" if args.azimuth else "") + f"` on {machine}, "
            f"kneereg {kneereg.__version__}, nanodrr {version('nanodrr')} (its `grid_sample` path, the only one on CPU), "
            f"torch {torch.__version__} (CPU); same volumes, poses and worker process protocol as above. Matched "
            f"accuracy: the reference is nanodrr's converged image ({NANODRR_REF_SAMPLES} samples/ray); each side runs "
            f"at its fastest setting within rel. L1 {MATCH_L1:g} of it (nanodrr: fewest of "
            f"{', '.join(map(str, NANODRR_SAMPLES))} samples/ray; kneereg trilinear: largest step of "
            f"{', '.join(f'{f:g}' for f in STEP_FACTORS)} x the finest spacing; slices: most planes per sample of "
            f"{', '.join(map(str, SLICE_PLANES))}; slabs: of {', '.join(map(str, SLAB_PLANES))}, on the volume's slab "
            "stack, its planes averaged along the view's rays (shear-warp; axis-aligned at AP), built once "
            "per volume, step and view direction like nanodrr's Subject (its build time is in the method column, "
            "not in the render times; render_drr reuses it for every pose whose slopes round to the same 1/64); "
            "each scan stops at its first miss). "
            "kneereg's Siddon image is compared with the same reference and timed only where it is within tolerance. "
            "The rel. L1 columns are against the reference; kneereg's converged trilinear image sits ~2e-4 from it (the "
            "interpolants differ in the outer half-voxel: nanodrr zero-pads, kneereg clamps to the box face). "
            f"Medians of {args.repeat_nanodrr} nanodrr / {args.repeat_kneereg} kneereg renders in three alternating blocks. "
            "Samples per DRR: samples/ray x rays crossing nanodrr's support (nanodrr), chord / step summed over rays "
            f"(kneereg). Volume sources: {sources(rows_n)}. {load}{note}",
            "",
            table_nanodrr(rows_n),
        ])
    old = args.out.read_text() if args.out.exists() else ""
    md = merge_sections(old, "# DRR benchmark: kneereg vs DiffDRR and nanodrr", sections)
    print(md)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md)


if __name__ == "__main__":
    main()
