"""Robust PnP: LO-RANSAC over P3P hypotheses with a robust Levenberg-Marquardt, in Rust.

The solver (``rust/src/pnp/``) follows PoseLib's layering: Lambda-Twist P3P minimal
solves from seeded serial sampling, MSAC scoring in parallel (rayon) with an SPRT
early exit, local optimisation of every new best model, adaptive termination, and a
final robust LM on all inliers whose normal equations give the pose covariance. The
GIL is released during the solve; a seeded result does not depend on the number of
threads (``RAYON_NUM_THREADS``).

Conventions (DESIGN.md): ``points_3d`` are bone-frame mm, ``points_2d`` pixels
``(u, v)`` with pixel centres at integers, ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
(zero skew), and the pose maps bone -> camera, ``Xc = R Xb + t``,
``(u, v, 1) ~ K Xc``. The camera z axis points from the X-ray source to the detector,
so ``t_z`` is the source-to-object distance: the weakly constrained *depth* of a
single narrow cone-beam view.

Example::

    >>> import numpy as np, kneereg
    >>> rng = np.random.default_rng(0)
    >>> K = np.array([[625.0, 0, 63.5], [0, 625.0, 63.5], [0, 0, 1]])
    >>> X = rng.uniform(-1, 1, (500, 3)) * [20, 20, 60]          # (N, 3) bone, mm
    >>> T = kneereg.canonical_view(0.3, 700.0).matrix               # (4, 4)
    >>> xc = X @ T[:3, :3].T + T[:3, 3]                             # (N, 3) camera
    >>> uv = xc[:, :2] / xc[:, 2:] * 625.0 + 63.5                   # (N, 2) px
    >>> uv[:300] = rng.uniform(0, 128, (300, 2))                    # 60 % outliers
    >>> res = kneereg.solve_pnp(uv, X, K, seed=0)
    >>> bool(res.success), int(res.inliers[300:].sum())
    (True, 200)
    >>> bool(np.allclose(res.pose, T, atol=1e-6))
    True
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from . import _core

__all__ = ["PnPResult", "PnPStats", "solve_epnp", "solve_pnp", "solve_pnp_multiview"]


@dataclass(frozen=True)
class PnPStats:
    """Counters of one robust solve."""

    iterations: int  # minimal samples drawn
    hypotheses: int  # P3P poses scored
    local_optimizations: int  # LO runs (one per new best model)
    refine_iterations: int  # LM iterations of the final refinement
    num_inliers: int  # inliers of the returned pose (all views)
    inlier_ratio: float  # num_inliers / N
    score: float  # MSAC score sum_i w_i min(r_i^2, thr^2), px^2 (lower is better)
    time_s: float  # wall time inside the Rust solve


@dataclass(frozen=True)
class PnPResult:
    """The outcome of :func:`solve_pnp` / :func:`solve_pnp_multiview`.

    ``success=False`` comes with a ``reason`` (too few inliers, all outliers,
    degenerate geometry); its ``pose`` is then only the best candidate and must not be
    used as a registration.

    Attributes:
        success: a pose was found and is observable from its inliers.
        reason: ``""`` on success, else why not.
        pose: ``(4, 4)`` float64, bone -> (reference) camera.
        inliers: ``(N,)`` bool for a single view; for multi-view a list with one
            ``(N_v,)`` bool array per view (input order).
        stats: :class:`PnPStats`.
        covariance: ``(6, 6)`` float64 or ``None``: parameter order
            ``(w_x, w_y, w_z, t_x, t_y, t_z)``, a rotation vector (rad) applied on
            the left in the (reference) camera frame, ``R <- exp([w]) R``, then the
            camera-frame translation ``t <- t + dt`` (mm); from the final LM normal
            equations scaled by the residual variance.
        std_rotation_deg: ``(3,)`` standard deviation of ``w`` about the camera
            x, y, z axes, degrees.
        std_translation_mm: ``(3,)`` standard deviation of ``t`` along camera x, y
            (in-plane, detector-parallel) and z (depth), mm.
    """

    success: bool
    reason: str
    pose: np.ndarray
    inliers: Any
    stats: PnPStats
    covariance: np.ndarray | None = None
    std_rotation_deg: np.ndarray | None = field(default=None)
    std_translation_mm: np.ndarray | None = field(default=None)


# Defaults, shared by both entry points (documented in solve_pnp).
_DEFAULTS: dict[str, Any] = dict(
    threshold=2.0,
    confidence=0.999,
    min_iterations=50,
    max_iterations=10000,
    seed=0,
    local_optimization=True,
    refine=True,
    loss="huber",
    loss_scale=None,
    refine_iterations=50,
    min_inliers=6,
    sprt=True,
    num_threads=None,
)


def _real_array(name: str, a: Any) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    # One conversion (float32/int -> float64, C-contiguous); float64 input is not copied.
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return arr


def _points(name: str, a: Any, cols: int) -> np.ndarray:
    arr = _real_array(name, a)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{name}: expected shape (N, {cols}), got {arr.shape}")
    return arr


def _intrinsics(K: Any) -> np.ndarray:
    k = _real_array("K", K)
    if k.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {k.shape}")
    if abs(np.linalg.det(k)) <= 1e-12 * max(np.abs(k).max(), 1e-300) ** 3:
        raise ValueError(f"K: singular intrinsic matrix (det = {np.linalg.det(k):.3g})")
    return k


def _weights(w: Any, n: int) -> np.ndarray | None:
    if w is None:
        return None
    arr = _real_array("weights", w)
    if arr.shape != (n,):
        raise ValueError(f"weights: expected shape ({n},) to match points_2d, got {arr.shape}")
    if (arr < 0).any():
        raise ValueError("weights: expected non-negative values")
    return arr


def _view(points_2d: Any, points_3d: Any, K: Any, weights: Any, where: str = "") -> tuple:
    p2 = _points(f"{where}points_2d", points_2d, 2)
    p3 = _points(f"{where}points_3d", points_3d, 3)
    if len(p2) != len(p3):
        raise ValueError(f"{where}points_3d: expected {len(p2)} rows to match points_2d, got {len(p3)}")
    return p2, p3, _intrinsics(K), _weights(weights, len(p2))


def _options(options: dict[str, Any]) -> dict[str, Any]:
    unknown = set(options) - set(_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)}; expected some of {sorted(_DEFAULTS)}")
    out = {**_DEFAULTS, **options}
    if out["num_threads"] is not None and (int(out["num_threads"]) != out["num_threads"] or out["num_threads"] < 1):
        raise ValueError(f"num_threads: expected None or an integer >= 1, got {out['num_threads']!r}")
    for k in ("min_iterations", "max_iterations", "seed", "refine_iterations", "min_inliers"):
        if int(out[k]) != out[k] or out[k] < 0:
            raise ValueError(f"{k}: expected a non-negative integer, got {out[k]!r}")
        out[k] = int(out[k])
    return out


def _result(d: dict, splits: Sequence[int] | None = None) -> PnPResult:
    cov = d["covariance"]
    std_r = std_t = None
    if cov is not None:
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        std_r, std_t = np.degrees(sd[:3]), sd[3:]
    inliers = np.asarray(d["inliers"], dtype=bool)
    if splits is not None:
        inliers = list(np.split(inliers, np.cumsum(splits)[:-1]))
    return PnPResult(
        success=bool(d["success"]),
        reason=str(d["reason"]),
        pose=np.asarray(d["pose"], dtype=np.float64),
        inliers=inliers,
        stats=PnPStats(**d["stats"]),
        covariance=cov,
        std_rotation_deg=std_r,
        std_translation_mm=std_t,
    )


def solve_pnp(points_2d: Any, points_3d: Any, K: Any, *, weights: Any = None, **options: Any) -> PnPResult:
    """Robust pose of a rigid object from 2D-3D correspondences in one view.

    Args:
        points_2d: ``(N, 2)`` pixels ``(u, v)``; float32 or float64 (converted once).
        points_3d: ``(N, 3)`` bone-frame points, mm.
        K: ``(3, 3)`` intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        weights: ``(N,)`` non-negative match confidences (None: all 1); they weight
            the MSAC score and the LM (a zero weight removes a point).
        threshold: inlier threshold on the reprojection error, px (2.0).
        confidence: termination confidence of having sampled an all-inlier set (0.999).
        min_iterations / max_iterations: bounds on minimal samples (50 / 10000).
        seed: sampler seed (0); same seed, same result, on any thread count.
        local_optimization: re-fit each new best model on its inliers (True).
        refine: final robust LM on all inliers (True).
        loss: ``"huber"`` (default), ``"cauchy"`` or ``"squared"`` for the LM;
        loss_scale: its scale in px (None: ``threshold``).
        refine_iterations: LM iteration cap (50).
        min_inliers: fewest inliers for success (6; capped at N); the solver also
            demands more inliers than chance alignments of outliers would give.
        sprt: SPRT early rejection of bad hypotheses (True).
        num_threads: None (default) scores on rayon's global pool
            (``RAYON_NUM_THREADS``, all cores by default); an integer uses a cached
            pool of that many threads. The result does not depend on it.

    Returns:
        :class:`PnPResult` (``pose`` bone -> camera).

    Raises:
        ValueError: wrong shapes/dtypes, NaN/inf, mismatched lengths, ``N < 4``,
            a singular or skewed ``K``, negative weights, bad option values.
    """
    p2, p3, k, w = _view(points_2d, points_3d, K, weights)
    if len(p2) < 4:
        raise ValueError(f"points_2d: need at least 4 correspondences, got {len(p2)}")
    return _result(_core.solve_pnp(p2, p3, k, w, **_options(options)))


def solve_pnp_multiview(views: Sequence[tuple], *, weights: Sequence[Any] | None = None, **options: Any) -> PnPResult:
    """Robust pose of one rigid object seen by several calibrated views.

    Args:
        views: list of ``(points_2d (N_v, 2), points_3d (N_v, 3), K (3, 3),
            T_view_ref (4, 4))`` or the same with a fifth item ``weights (N_v,)``.
            ``T_view_ref`` maps the *reference* camera frame to view ``v``'s camera
            frame (identity for the reference view itself).
        weights: optional list with one ``(N_v,)`` array (or None) per view, an
            alternative to the fifth tuple item.
        **options: as in :func:`solve_pnp`.

    Minimal samples are drawn from one view at a time (the view picked in proportion
    to its number of correspondences): P3P in that view's camera, mapped to the
    reference camera by ``T_view_ref^-1``; scoring and refinement use all views.

    Returns:
        :class:`PnPResult` with ``pose`` bone -> reference camera, ``inliers`` a list of
        per-view bool masks, and the covariance in the reference camera frame.
    """
    if isinstance(views, (str, bytes)) or not isinstance(views, Sequence) or len(views) == 0:
        raise ValueError("views: expected a non-empty list of (points_2d, points_3d, K, T_view_ref[, weights])")
    if weights is not None and len(weights) != len(views):
        raise ValueError(f"weights: expected one entry per view ({len(views)}), got {len(weights)}")
    packed = []
    for i, v in enumerate(views):
        if not isinstance(v, (tuple, list)) or len(v) not in (4, 5):
            raise ValueError(f"views[{i}]: expected (points_2d, points_3d, K, T_view_ref[, weights])")
        w = v[4] if len(v) == 5 else (weights[i] if weights is not None else None)
        p2, p3, k, wv = _view(v[0], v[1], v[2], w, where=f"views[{i}].")
        t = _real_array(f"views[{i}].T_view_ref", v[3])
        if t.shape != (4, 4):
            raise ValueError(f"views[{i}].T_view_ref: expected shape (4, 4), got {t.shape}")
        packed.append((p2, p3, k, t, wv))
    n = [len(p[0]) for p in packed]
    if sum(n) < 4:
        raise ValueError(f"views: need at least 4 correspondences in total, got {sum(n)}")
    return _result(_core.solve_pnp_multiview(packed, **_options(options)), splits=n)


def solve_epnp(points_2d: Any, points_3d: Any, K: Any) -> np.ndarray:
    """EPnP (Lepetit et al. 2009, Gauss-Newton on the betas) for all-inlier data.

    ``points_2d (N, 2)`` px, ``points_3d (N, 3)`` non-coplanar, ``N >= 4`` (5 or more
    recommended); returns the ``(4, 4)`` bone -> camera pose. No outlier handling:
    use :func:`solve_pnp` for matched correspondences.
    """
    p2, p3, k, _ = _view(points_2d, points_3d, K, None)
    if len(p2) < 4:
        raise ValueError(f"points_2d: need at least 4 correspondences, got {len(p2)}")
    return np.asarray(_core.epnp(p2, p3, k))
