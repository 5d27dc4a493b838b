"""Benchmark: kneereg's RANSAC-PnP against OpenCV and PoseLib on the same scenes.

Every solver sees the same synthetic correspondences in one process: a bone-sized
point cloud (40 x 40 x 120 mm) viewed by the paper's cone beam (sdd 1000 mm,
128 x 128 detector, 1.6 mm pixels: fx = 625 px) ~700 mm from the source, azimuth
+-90 deg, tilt +-15 deg, 0.5 px inlier noise, outliers uniform over the image;
N in {200, 1000, 5000}, outlier ratio in {0.3, 0.6, 0.8}. All solvers get the same
inlier threshold and confidence. Two-view rows add a lateral view (the AP pose
turned 90 deg about the long axis) and compare with PoseLib's generalized solver.

Metrics per cell: median wall time per solve, success rate (rotation < 2 deg and
translation < 5 mm), median rotation error and the camera-frame translation error
split into in-plane (perpendicular to the ray through the bone centre) and depth
(along it); the "oracle" row is LM from the true pose on the true inliers (the
accuracy floor). ``x fastest`` is the fastest peer's median time over the row's.

    python benchmarks/pnp.py            # 50 trials per cell
    python benchmarks/pnp.py --quick    # 5 trials, a smoke run
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

import kneereg

K = np.array([[625.0, 0.0, 63.5], [0.0, 625.0, 63.5], [0.0, 0.0, 1.0]])
CAMERA = {"model": "PINHOLE", "width": 128, "height": 128, "params": [625.0, 625.0, 63.5, 63.5]}


def make_pose(rng: np.random.Generator) -> np.ndarray:
    az = rng.uniform(-np.pi / 2, np.pi / 2)
    base = kneereg.canonical_view(az, 700.0).matrix
    axis = rng.normal(size=3)
    tilt = axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, 15))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(tilt)[0] @ base[:3, :3]
    T[:3, 3] = [rng.uniform(-20, 20), rng.uniform(-20, 20), 700.0 + rng.uniform(-30, 30)]
    return T


def correspondences(rng, T, n, ratio, noise=0.5):
    X = rng.uniform(-0.5, 0.5, (n, 3)) * [40.0, 40.0, 120.0]  # (N, 3) bone frame, mm
    xc = X @ T[:3, :3].T + T[:3, 3]
    uv = xc[:, :2] / xc[:, 2:] * 625.0 + 63.5 + rng.normal(0, noise, (n, 2))  # (N, 2)
    n_out = int(round(ratio * n))
    out = rng.permutation(n)[:n_out]
    uv[out] = rng.uniform(-0.5, 127.5, (n_out, 2))
    truth = np.ones(n, bool)
    truth[out] = False
    return X, uv, truth


def lateral(T_ap: np.ndarray) -> np.ndarray:
    spin = np.eye(4)
    spin[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
    T = T_ap @ spin
    T[:3, 3] = T_ap[:3, 3]
    return T


def errors(T_est, T):
    if T_est is None:
        return np.inf, np.inf, np.inf
    c = (np.trace(T_est[:3, :3].T @ T[:3, :3]) - 1) / 2
    rot = np.degrees(np.arccos(np.clip(c, -1, 1)))
    d = T_est[:3, 3] - T[:3, 3]
    ray = T[:3, 3] / np.linalg.norm(T[:3, 3])
    depth = abs(d @ ray)
    inplane = np.linalg.norm(d - (d @ ray) * ray)
    return rot, inplane, depth


def to_T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


# --- solvers: (X, uv, scene) -> 4x4 or None --------------------------------------------


def cv_ransac(flag, thr, conf):
    def run(X, uv, s):
        ok, rvec, tvec, _ = cv2.solvePnPRansac(
            X, uv, K, None, iterationsCount=10000, reprojectionError=thr, confidence=conf, flags=flag
        )
        return to_T(cv2.Rodrigues(rvec)[0], tvec) if ok else None

    return run


def poselib_single(thr, conf):
    import poselib

    ropt = {"max_reproj_error": thr, "success_prob": conf, "max_iterations": 10000, "min_iterations": 50}

    def run(X, uv, s):
        p, _ = poselib.estimate_absolute_pose(uv, X, CAMERA, ropt, {})
        return to_T(p.R, p.t)

    return run


def kneereg_single(thr, conf, threads):
    def run(X, uv, s):
        r = kneereg.solve_pnp(uv, X, K, threshold=thr, confidence=conf, num_threads=threads)
        return r.pose if r.success else None

    return run


def oracle_single(X, uv, s):
    T, truth = s["T"], s["truth"]
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    tvec = T[:3, 3].reshape(3, 1).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
    rvec, tvec = cv2.solvePnPRefineLM(X[truth].copy(), uv[truth].copy(), K, None, rvec, tvec, criteria=crit)
    return to_T(cv2.Rodrigues(rvec)[0], tvec)


def kneereg_multi(thr, conf, threads):
    def run(s):
        views = [(s["uv"], s["X"], K, np.eye(4)), (s["uv2"], s["X2"], K, s["rel"])]
        r = kneereg.solve_pnp_multiview(views, threshold=thr, confidence=conf, num_threads=threads)
        return r.pose if r.success else None

    return run


def poselib_multi(thr, conf):
    import poselib

    ropt = {"max_reproj_error": thr, "success_prob": conf, "max_iterations": 10000, "min_iterations": 50}

    def run(s):
        ext = [poselib.CameraPose(), poselib.CameraPose()]
        ext[1].R, ext[1].t = s["rel"][:3, :3], s["rel"][:3, 3]
        p, _ = poselib.estimate_generalized_absolute_pose([s["uv"], s["uv2"]], [s["X"], s["X2"]], ext, [CAMERA] * 2, ropt, {})
        return to_T(p.R, p.t)

    return run


def oracle_multi(s):
    import poselib

    ext = [poselib.CameraPose(), poselib.CameraPose()]
    ext[1].R, ext[1].t = s["rel"][:3, :3], s["rel"][:3, 3]
    init = poselib.CameraPose()
    init.R, init.t = s["T"][:3, :3], s["T"][:3, 3]
    t1, t2 = s["truth"], s["truth2"]
    p, _ = poselib.refine_generalized_absolute_pose(
        [s["uv"][t1], s["uv2"][t2]], [s["X"][t1], s["X2"][t2]], init, ext, [CAMERA] * 2, {"loss_type": "TRIVIAL"}
    )
    return to_T(p.R, p.t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="5 trials per cell (smoke run)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[200, 1000, 5000])
    ap.add_argument("--ratios", type=float, nargs="+", default=[0.3, 0.6, 0.8])
    ap.add_argument("--threshold", type=float, default=2.0, help="inlier threshold, px (all solvers)")
    ap.add_argument("--confidence", type=float, default=0.999, help="RANSAC confidence (all solvers)")
    ap.add_argument("--slow-trials", type=int, default=10, help="trials for OpenCV EPNP/AP3P RANSAC (seconds per solve at high outlier ratios)")
    ap.add_argument("--no-multiview", action="store_true")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "pnp.md"))
    args = ap.parse_args()
    trials = 5 if args.quick else args.trials
    slow_trials = min(2 if args.quick else args.slow_trials, trials)
    thr, conf = args.threshold, args.confidence
    ncpu = os.cpu_count() or 1

    single = [
        ("kneereg (1 thread)", kneereg_single(thr, conf, 1), False),
        (f"kneereg ({ncpu} threads)", kneereg_single(thr, conf, ncpu), False),
        ("cv2 USAC_MAGSAC", cv_ransac(cv2.USAC_MAGSAC, thr, conf), False),
        ("cv2 USAC_DEFAULT", cv_ransac(cv2.USAC_DEFAULT, thr, conf), False),
        ("cv2 AP3P", cv_ransac(cv2.SOLVEPNP_AP3P, thr, conf), True),
        ("cv2 EPNP", cv_ransac(cv2.SOLVEPNP_EPNP, thr, conf), True),
    ]
    try:
        import poselib  # noqa: F401

        single.append(("poselib", poselib_single(thr, conf), False))
        have_poselib = True
    except ImportError:
        have_poselib = False
    single.append(("oracle LM", oracle_single, False))
    multi = [
        ("kneereg 2-view (1 thread)", kneereg_multi(thr, conf, 1)),
        (f"kneereg 2-view ({ncpu} threads)", kneereg_multi(thr, conf, ncpu)),
    ]
    if have_poselib:
        multi += [("poselib generalized", poselib_multi(thr, conf)), ("oracle LM 2-view", oracle_multi)]

    # Warm-up (thread pools, caches).
    rng = np.random.default_rng(123)
    T = make_pose(rng)
    X, uv, truth = correspondences(rng, T, 500, 0.5)
    for _, f, _ in single[:2]:
        f(X, uv, {"T": T, "truth": truth})

    lines = [
        "# PnP benchmark (benchmarks/pnp.py)",
        "",
        f"{platform.processor() or platform.machine()}, {ncpu} logical cores, OpenCV {cv2.__version__}, "
        f"kneereg {kneereg.__version__}; {trials} trials per cell (OpenCV EPNP/AP3P: {slow_trials}); "
        f"threshold {thr} px, confidence {conf}, max 10000 iterations for every solver "
        "(PoseLib min_iterations 50). Time: median wall time per solve. "
        "Success: rot < 2 deg and |t| < 5 mm. Errors: medians over all trials. "
        "`x fastest`: fastest peer's median time / this row's.",
        "",
    ]
    header = "| solver | time ms | success | rot deg | in-plane mm | depth mm | x fastest |"
    sep = "|---|---:|---:|---:|---:|---:|---:|"

    def table(title, rows):
        peers = [r for r in rows if not r[0].startswith(("kneereg", "oracle"))]
        fastest = min((r[1] for r in peers), default=np.nan)
        out = [f"### {title}", "", header, sep]
        for name, tm, sr, er, ip, dp in rows:
            out.append(f"| {name} | {tm:.2f} | {sr:.0%} | {er:.3f} | {ip:.3f} | {dp:.3f} | {fastest / tm:.1f} |")
        print("\n".join(out) + "\n", flush=True)
        return out + [""]

    for n in args.sizes:
        for ratio in args.ratios:
            rng = np.random.default_rng(1000 * n + int(ratio * 100))
            scenes = []
            for _ in range(trials):
                T = make_pose(rng)
                X, uv, truth = correspondences(rng, T, n, ratio)
                T2 = lateral(T)
                X2, uv2, truth2 = correspondences(rng, T2, n, ratio)
                scenes.append(dict(T=T, X=X, uv=uv, truth=truth, X2=X2, uv2=uv2, truth2=truth2, rel=T2 @ np.linalg.inv(T)))
            res = {name: [] for name, _, _ in single}
            mres = {name: [] for name, _ in multi}
            for i, s in enumerate(scenes):  # interleaved: machine load hits all solvers alike
                for name, f, slow in single:
                    if slow and i >= slow_trials:
                        continue
                    t0 = time.perf_counter()
                    Te = f(s["X"], s["uv"], s)
                    res[name].append((time.perf_counter() - t0, *errors(Te, s["T"])))
                if not args.no_multiview:
                    for name, f in multi:
                        t0 = time.perf_counter()
                        Te = f(s)
                        mres[name].append((time.perf_counter() - t0, *errors(Te, s["T"])))

            def summarize(d):
                rows = []
                for name, v in d.items():
                    if not v:
                        continue
                    a = np.array(v)
                    ok = (a[:, 1] < 2.0) & (np.hypot(a[:, 2], a[:, 3]) < 5.0)
                    rows.append((name, 1e3 * np.median(a[:, 0]), ok.mean(), *np.median(a[:, 1:], axis=0)))
                return rows

            lines += table(f"one view, N = {n}, {ratio:.0%} outliers", summarize(res))
            if not args.no_multiview:
                lines += table(f"two views (AP + lateral), N = {n} per view, {ratio:.0%} outliers", summarize(mres))

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
