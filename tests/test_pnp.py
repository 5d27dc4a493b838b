"""RANSAC-PnP (rust/src/pnp/) against closed forms, OpenCV and PoseLib."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest

import kneereg
from kneereg import _core
from kneereg.pnp import solve_epnp

K = np.array([[625.0, 0.0, 63.5], [0.0, 625.0, 63.5], [0.0, 0.0, 1.0]])


def rot_err(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) of a^-1 b, accurate for tiny angles (Rodrigues, not arccos)."""
    rel = a[:3, :3].T @ b[:3, :3]
    u, _, vt = np.linalg.svd(rel)  # project onto SO(3) first (round-off)
    return float(np.linalg.norm(cv2.Rodrigues(u @ vt)[0]))


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """The paper's setting: azimuth +-90 deg, tilt +-15 deg, ~700 mm depth."""
    az = rng.uniform(-np.pi / 2, np.pi / 2)
    base = kneereg.canonical_view(az, 700.0).matrix
    tilt = rng.uniform(-1, 1, 3)
    tilt *= np.radians(15.0) * rng.uniform() / max(np.linalg.norm(tilt), 1e-12)
    R_tilt, _ = cv2.Rodrigues(tilt)
    T = np.eye(4)
    T[:3, :3] = R_tilt @ base[:3, :3]
    T[:3, 3] = [rng.uniform(-20, 20), rng.uniform(-20, 20), 700.0 + rng.uniform(-30, 30)]
    return T


def project(T: np.ndarray, X: np.ndarray, k: np.ndarray = K) -> np.ndarray:
    xc = X @ T[:3, :3].T + T[:3, 3]  # (N, 3)
    h = xc @ k.T
    return h[:, :2] / h[:, 2:]  # (N, 2)


def scene(rng, n=500, outlier_ratio=0.0, noise=0.0, T=None):
    T = random_pose(rng) if T is None else T
    X = rng.uniform(-1, 1, (n, 3)) * [20.0, 20.0, 60.0]  # (N, 3) bone-sized, mm
    uv = project(T, X) + rng.normal(0, noise, (n, 2))
    n_out = int(round(outlier_ratio * n))
    out = rng.permutation(n)[:n_out]
    uv[out] = rng.uniform(-0.5, 127.5, (n_out, 2))
    truth = np.ones(n, bool)
    truth[out] = False
    return T, X, uv, truth


# --- exact recovery -------------------------------------------------------------------


def test_exact_recovery_ransac_epnp_noise_free():
    rng = np.random.default_rng(0)
    for _ in range(5):
        T, X, uv, truth = scene(rng, n=400, outlier_ratio=0.5)
        res = kneereg.solve_pnp(uv, X, K, seed=1)
        assert res.success, res.reason
        assert rot_err(res.pose, T) < 1e-6
        assert np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 1e-6
        assert (res.inliers == truth).mean() > 0.99
        Te = solve_epnp(uv[truth], X[truth], K)
        assert rot_err(Te, T) < 1e-6 and np.linalg.norm(Te[:3, 3] - T[:3, 3]) < 1e-6


def test_p3p_all_real_roots_match_poselib():
    poselib = pytest.importorskip("poselib")
    rng = np.random.default_rng(1)
    checked = multi = 0
    for _ in range(300):
        R, _ = cv2.Rodrigues(rng.uniform(-3, 3, 3))
        t = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(4, 6)])
        X = rng.uniform(-2, 2, (3, 3))
        xc = X @ R.T + t
        if (xc[:, 2] <= 0).any():
            continue
        f = xc / np.linalg.norm(xc, axis=1, keepdims=True)
        ours = _core.p3p(f, X)  # (S, 4, 4)
        theirs = poselib.p3p(list(f), list(X))
        assert len(ours) == len(theirs)
        for P in theirs:  # every PoseLib root is one of ours
            Rp, tp = P.R, P.t
            d = [rot_err(o, np.block([[Rp, tp[:, None]], [0, 0, 0, 1]])) + np.linalg.norm(o[:3, 3] - tp) for o in ours]
            assert min(d) < 1e-6
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        assert min(rot_err(o, T) + np.linalg.norm(o[:3, 3] - t) for o in ours) < 1e-7
        checked += 1
        multi += len(ours) > 1
    assert checked > 250 and multi > 0


# --- agreement with OpenCV -----------------------------------------------------------


def test_agrees_with_opencv_on_noisy_inliers():
    rng = np.random.default_rng(2)
    for _ in range(3):
        T, X, uv, _ = scene(rng, n=300, noise=0.5)
        ok, rvec, tvec = cv2.solvePnP(X, uv, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        # Polish OpenCV's LM to convergence so both sides sit on the least-squares optimum.
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-15)
        rvec, tvec = cv2.solvePnPRefineLM(X, uv, K, None, rvec, tvec, criteria=crit)
        Tc = np.eye(4)
        Tc[:3, :3], Tc[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        res = kneereg.solve_pnp(uv, X, K, loss="squared", threshold=4.0)
        assert res.success and res.inliers.all()
        assert rot_err(res.pose, Tc) < 1e-7
        assert np.linalg.norm(res.pose[:3, 3] - Tc[:3, 3]) < 1e-4


@pytest.mark.parametrize("ratio", [0.3, 0.6, 0.8])
def test_recovery_under_outliers(ratio):
    rng = np.random.default_rng(int(ratio * 10))
    for _ in range(5):
        T, X, uv, truth = scene(rng, n=1000, outlier_ratio=ratio, noise=0.5)
        res = kneereg.solve_pnp(uv, X, K)
        assert res.success, res.reason
        assert np.degrees(rot_err(res.pose, T)) < 2.0
        assert np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 5.0
        # The inlier mask finds the true inliers (a few outliers fall within 2 px).
        assert (res.inliers & truth).sum() >= 0.97 * truth.sum()
        assert (res.inliers & ~truth).sum() <= 0.02 * (~truth).sum() + 2


def test_covariance_matches_numerical_jacobian():
    rng = np.random.default_rng(3)
    T, X, uv, _ = scene(rng, n=200, noise=0.5)
    res = kneereg.solve_pnp(uv, X, K, loss="squared", threshold=5.0)
    assert res.success and res.covariance.shape == (6, 6)

    def resid(p):
        R = cv2.Rodrigues(p[:3])[0] @ res.pose[:3, :3]
        t = res.pose[:3, 3] + p[3:]
        pr, _ = cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, None)
        return (pr.reshape(-1, 2) - uv).ravel()

    r0 = resid(np.zeros(6))
    J = np.stack([(resid(e * 1e-6) - resid(-e * 1e-6)) / 2e-6 for e in np.eye(6)], axis=1)  # (2N, 6)
    sigma2 = r0 @ r0 / (len(r0) - 6)
    cov = sigma2 * np.linalg.inv(J.T @ J)
    np.testing.assert_allclose(res.covariance, cov, rtol=2e-3, atol=1e-12)
    # Single view: depth is by far the least certain translation.
    assert res.std_translation_mm[2] > 5 * res.std_translation_mm[:2].max()
    np.testing.assert_allclose(res.std_rotation_deg, np.degrees(np.sqrt(np.diag(cov)[:3])), rtol=2e-3)


# --- determinism and threads ---------------------------------------------------------

_DETERMINISM_SCRIPT = """
import json, numpy as np, kneereg
rng = np.random.default_rng(7)
X = rng.uniform(-1, 1, (2000, 3)) * [20, 20, 60]
T = kneereg.canonical_view(0.4, 700.0).matrix
xc = X @ T[:3, :3].T + T[:3, 3]
uv = xc[:, :2] / xc[:, 2:] * 625.0 + 63.5 + rng.normal(0, 0.5, (2000, 2))
uv[:1400] = rng.uniform(0, 128, (1400, 2))
K = np.array([[625.0, 0, 63.5], [0, 625.0, 63.5], [0, 0, 1]])
r = kneereg.solve_pnp(uv, X, K, seed=11)
print(json.dumps({"pose": r.pose.tobytes().hex(), "inl": np.packbits(r.inliers).tobytes().hex(),
                  "it": r.stats.iterations, "ok": r.success}))
"""


def test_seeded_determinism_across_thread_counts():
    out = []
    for threads in ("1", "2"):
        env = {**os.environ, "RAYON_NUM_THREADS": threads}
        p = subprocess.run([sys.executable, "-c", _DETERMINISM_SCRIPT], env=env, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        out.append(json.loads(p.stdout))
    assert out[0]["ok"] and out[0] == out[1]


def test_same_seed_same_result_other_seed_valid():
    rng = np.random.default_rng(4)
    T, X, uv, _ = scene(rng, n=600, outlier_ratio=0.6, noise=0.5)
    a = kneereg.solve_pnp(uv, X, K, seed=3)
    b = kneereg.solve_pnp(uv, X, K, seed=3)
    c = kneereg.solve_pnp(uv.astype(np.float32).astype(np.float64), X, K, seed=99)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.inliers, b.inliers)
    assert c.success and np.degrees(rot_err(c.pose, T)) < 2.0


def test_threaded_calls_release_the_gil_and_agree():
    rng = np.random.default_rng(5)
    T, X, uv, _ = scene(rng, n=1000, outlier_ratio=0.7, noise=0.5)
    ref = kneereg.solve_pnp(uv, X, K, seed=2)
    results = [None] * 4

    def work(i):
        results[i] = kneereg.solve_pnp(uv, X, K, seed=2)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(np.array_equal(r.pose, ref.pose) for r in results)


# --- multi-view -----------------------------------------------------------------------


def test_two_views_reduce_depth_error():
    poselib = pytest.importorskip("poselib")
    rng = np.random.default_rng(6)
    d1, d2, dp = [], [], []
    for _ in range(8):
        T_ap = random_pose(rng)
        T_lat = T_ap.copy()
        # Lateral: the AP pose turned 90 deg about the bone's long axis.
        spin = np.eye(4)
        spin[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, np.pi / 2]))[0]
        T_lat = T_ap @ spin
        T_lat[:3, 3] = T_ap[:3, 3]
        rel = T_lat @ np.linalg.inv(T_ap)  # reference (AP) camera -> lateral camera
        _, X1, uv1, _ = scene(rng, n=400, outlier_ratio=0.5, noise=0.5, T=T_ap)
        _, X2, uv2, _ = scene(rng, n=400, outlier_ratio=0.5, noise=0.5, T=T_lat)
        one = kneereg.solve_pnp(uv1, X1, K)
        two = kneereg.solve_pnp_multiview([(uv1, X1, K, np.eye(4)), (uv2, X2, K, rel)])
        assert one.success and two.success
        assert isinstance(two.inliers, list) and [len(m) for m in two.inliers] == [400, 400]
        d1.append(abs(one.pose[2, 3] - T_ap[2, 3]))
        d2.append(abs(two.pose[2, 3] - T_ap[2, 3]))
        assert two.std_translation_mm[2] < one.std_translation_mm[2]
        # PoseLib's generalized solver on the same data as an independent reference.
        cams = [{"model": "PINHOLE", "width": 128, "height": 128, "params": [625.0, 625.0, 63.5, 63.5]}] * 2
        exts = [poselib.CameraPose(), poselib.CameraPose()]
        exts[1].R, exts[1].t = rel[:3, :3], rel[:3, 3]
        pl, _ = poselib.estimate_generalized_absolute_pose([uv1, uv2], [X1, X2], exts, cams, {"max_reproj_error": 2.0}, {})
        dp.append(abs(pl.t[2] - T_ap[2, 3]))
    assert np.median(d2) < 0.3 * np.median(d1)
    assert np.median(d2) < 2.0 * np.median(dp) + 0.05


# --- weights --------------------------------------------------------------------------


def test_weights_zero_equals_removal_vs_opencv():
    rng = np.random.default_rng(8)
    T, X, uv, _ = scene(rng, n=300, noise=0.3)
    bad = rng.permutation(300)[:60]
    uv_b = uv.copy()
    uv_b[bad] += 1.2  # corrupted, still inside the threshold
    w = np.ones(300)
    w[bad] = 0.0
    keep = w > 0
    ok, rvec, tvec = cv2.solvePnP(X[keep], uv[keep], K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-15)
    rvec, tvec = cv2.solvePnPRefineLM(X[keep], uv[keep], K, None, rvec, tvec, criteria=crit)
    Tc = np.eye(4)
    Tc[:3, :3], Tc[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    res_w = kneereg.solve_pnp(uv_b, X, K, weights=w, loss="squared", threshold=4.0)
    res_u = kneereg.solve_pnp(uv_b, X, K, loss="squared", threshold=4.0)
    assert rot_err(res_w.pose, Tc) < 1e-7 and np.linalg.norm(res_w.pose[:3, 3] - Tc[:3, 3]) < 1e-4
    assert np.linalg.norm(res_u.pose[:3, 3] - Tc[:3, 3]) > 1e-2  # the corruption matters
    # An integer weight is the same as repeating the correspondence.
    w2 = np.ones(300)
    w2[:50] = 3.0
    rep = np.r_[np.arange(300), np.arange(50), np.arange(50)]
    a = kneereg.solve_pnp(uv_b, X, K, weights=w2, loss="squared", threshold=4.0)
    b = kneereg.solve_pnp(uv_b[rep], X[rep], K, loss="squared", threshold=4.0)
    assert rot_err(a.pose, b.pose) < 1e-9 and np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]) < 1e-6


# --- bad and degenerate input ----------------------------------------------------------


def test_bad_input_raises_value_error():
    rng = np.random.default_rng(9)
    _, X, uv, _ = scene(rng, n=50)
    with pytest.raises(ValueError, match="at least 4"):
        kneereg.solve_pnp(uv[:3], X[:3], K)
    bad = uv.copy()
    bad[5, 1] = np.nan
    with pytest.raises(ValueError, match="points_2d.*NaN"):
        kneereg.solve_pnp(bad, X, K)
    badx = X.copy()
    badx[0, 0] = np.inf
    with pytest.raises(ValueError, match="points_3d"):
        kneereg.solve_pnp(uv, badx, K)
    with pytest.raises(ValueError, match="points_3d"):
        kneereg.solve_pnp(uv, X[:-1], K)
    with pytest.raises(ValueError, match=r"points_2d.*\(N, 2\)"):
        kneereg.solve_pnp(X, X, K)
    with pytest.raises(ValueError, match="K.*singular"):
        kneereg.solve_pnp(uv, X, np.diag([625.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="K"):
        kneereg.solve_pnp(uv, X, np.eye(4))
    with pytest.raises(ValueError, match="weights"):
        kneereg.solve_pnp(uv, X, K, weights=np.ones(49))
    with pytest.raises(ValueError, match="weights"):
        kneereg.solve_pnp(uv, X, K, weights=-np.ones(50))
    with pytest.raises(ValueError, match="threshold"):
        kneereg.solve_pnp(uv, X, K, threshold=-1.0)
    with pytest.raises(ValueError, match="confidence"):
        kneereg.solve_pnp(uv, X, K, confidence=1.5)
    with pytest.raises(ValueError, match="unknown option"):
        kneereg.solve_pnp(uv, X, K, tresh=2.0)
    with pytest.raises(ValueError, match="T_view_ref"):
        kneereg.solve_pnp_multiview([(uv, X, K, np.eye(3))])
    with pytest.raises(ValueError, match="views"):
        kneereg.solve_pnp_multiview([])
    with pytest.raises(ValueError, match="dtype"):
        kneereg.solve_pnp(uv.astype(complex), X, K)


def test_float32_input_is_accepted():
    rng = np.random.default_rng(10)
    T, X, uv, _ = scene(rng, n=300, outlier_ratio=0.4, noise=0.5)
    res = kneereg.solve_pnp(uv.astype(np.float32), X.astype(np.float32), K.astype(np.float32))
    assert res.success and np.degrees(rot_err(res.pose, T)) < 2.0


def test_degenerate_input_never_gives_a_silent_wrong_pose():
    rng = np.random.default_rng(11)
    # All outliers.
    X = rng.uniform(-1, 1, (300, 3)) * [20, 20, 60]
    uv = rng.uniform(0, 128, (300, 2))
    res = kneereg.solve_pnp(uv, X, K)
    assert not res.success and res.reason
    # Collinear 3D points (rotation about the line is unobservable).
    T = random_pose(rng)
    Xl = np.zeros((60, 3))
    Xl[:, 2] = np.linspace(-60, 60, 60)
    res = kneereg.solve_pnp(project(T, Xl), Xl, K)
    assert not res.success and res.reason
    # All points at one location.
    Xp = np.tile([1.0, 2.0, 3.0], (20, 1))
    res = kneereg.solve_pnp(project(T, Xp), Xp, K)
    assert not res.success
    # Coplanar points on a plane through the X-ray source (the image is a line).
    n = 80
    a, b = rng.uniform(-30, 30, n), rng.uniform(-30, 30, n)
    xc = np.stack([a, np.zeros(n), 700.0 + b], axis=1)  # camera frame, y = 0 plane
    Xb = (xc - T[:3, 3]) @ T[:3, :3]  # bone frame
    res = kneereg.solve_pnp(project(T, Xb), Xb, K)
    if res.success:  # allowed only if the pose is actually right
        assert np.degrees(rot_err(res.pose, T)) < 2.0 and np.linalg.norm(res.pose[:3, 3] - T[:3, 3]) < 5.0
    # A general planar target is a well-posed PnP and must be solved.
    Xq = np.c_[rng.uniform(-30, 30, (100, 2)), np.zeros(100)]
    res = kneereg.solve_pnp(project(T, Xq), Xq, K)
    assert res.success and rot_err(res.pose, T) < 1e-6
