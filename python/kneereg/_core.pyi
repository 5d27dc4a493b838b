"""Type stubs for the compiled core ``kneereg._core`` (rust/src/py/).

Conventions (binding, DESIGN.md): a volume is a C-contiguous float32 ``(I, J, K)``
array; voxel ``(i, j, k)`` has bone-frame centre ``origin + (i, j, k) * spacing`` (mm).
Poses are row-major float64 ``(4, 4)`` or ``(B, 4, 4)`` bone -> camera matrices,
``Xc = R Xb + t``. The camera has the source at the origin and +z towards the
detector plane ``z = sdd``; ``K = [[sdd/du, 0, cu], [0, sdd/dv, cv], [0, 0, 1]]``;
images are ``img[v, u]`` with shape ``(H, W)``. Projector arguments are always
``sdd, pixel_spacing=(du, dv), shape=(H, W), principal_point=(cu, cv)``.
All functions release the GIL and raise ``ValueError`` on bad input.
"""

import numpy as np
import numpy.typing as npt
from typing import Any

__version__: str

# PyO3 exports every registered function in __all__
__all__ = [
    "__version__",
    "render_drr",
    "render_drr_jacobian",
    "render_drr_labels",
    "slab_stack",
    "similarity_features",
    "sample_points",
    "project_points",
    "positive_sets",
    "match_features",
    "solve_pnp",
    "solve_pnp_multiview",
    "epnp",
    "p3p",
]

# --- DRR (rust/src/py/drr.rs) ---

def render_drr(
    volume: npt.NDArray[np.float32],
    spacing: tuple[float, float, float],
    origin: tuple[float, float, float],
    poses: npt.NDArray[np.float64],
    sdd: float,
    pixel_spacing: tuple[float, float],
    shape: tuple[int, int],
    principal_point: tuple[float, float],
    method: str = "siddon",
    step: float | None = None,
    slabs: npt.NDArray[np.float32] | None = None,
    mask: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.float32]:
    """``(B, H, W)`` line integrals; ``method`` is ``"siddon"``, ``"trilinear"``,
    ``"slices"`` or ``"slabs"`` (which needs ``slabs``, the :func:`slab_stack` for ``step``);
    0 where the ``(H, W)`` ``mask`` is False (those rays are not cast)."""

def render_drr_jacobian(
    volume: npt.NDArray[np.float32],
    spacing: tuple[float, float, float],
    origin: tuple[float, float, float],
    poses: npt.NDArray[np.float64],
    sdd: float,
    pixel_spacing: tuple[float, float],
    shape: tuple[int, int],
    principal_point: tuple[float, float],
    centre: tuple[float, float, float],
    mask: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.float32]:
    """``(B, 6, H, W)``: the slice-march DRR's derivative per radian of rotation about
    ``centre`` (volume frame, mm; camera axes) and per mm of translation (camera axes);
    0 where the ``(H, W)`` ``mask`` is False."""

def slab_stack(
    volume: npt.NDArray[np.float32],
    spacing: tuple[float, float, float],
    origin: tuple[float, float, float],
    step: float,
    shear: tuple[tuple[float, float], tuple[float, float], tuple[float, float]] | None = None,
) -> npt.NDArray[np.float32]:
    """Flat: per axis ``a``, the planes ``0, k_a, 2 k_a, ...`` along it, each averaged
    over the planes a slab-march sample at ``step`` mm stands for, along the line that
    moves ``shear[a]`` index units on the two other axes (in order) per plane along
    ``a`` (slopes within +-1; default none: along the axis)."""

def render_drr_labels(
    volume: npt.NDArray[np.float32],
    label_map: npt.NDArray[np.uint8],
    labels: list[int],
    spacing: tuple[float, float, float],
    origin: tuple[float, float, float],
    poses: npt.NDArray[np.float64],
    sdd: float,
    pixel_spacing: tuple[float, float],
    shape: tuple[int, int],
    principal_point: tuple[float, float],
) -> npt.NDArray[np.float32]:
    """``(B, L, H, W)``: channel ``c`` integrates voxels with ``label_map == labels[c]``."""

# --- similarity features (rust/src/py/features.rs) ---

def similarity_features(
    images: npt.NDArray[np.float64],
    mask: npt.NDArray[np.bool_],
    kinds: list[str],
    weights: list[float],
    blur: float = 0.0,
    local_sigma: float = 0.0,
    local_floor: float = 0.1,
    psf: float = 0.0,
    psf_counts: bool = True,
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """The refinement's similarity features (``kneereg.similarity._Features``, fused) of
    a ``(B, h, w)`` batch on a ``(h, w)`` mask: ``(B, len(kinds) * M)`` weighted
    z-scored parts (``kinds`` of ``"i"``, ``"gx"``, ``"gy"``; M mask pixels, row-major)
    and ``(B,)`` whether every part had spread. ``psf`` (Gaussian sigma, px) first
    blurs each image like the detector (of ``exp(-x)`` when ``psf_counts``); then
    ``blur``; ``local_sigma > 0`` standardises each part in that Gaussian window, its
    variance floored at ``(local_floor * spread over the mask)^2``. Gaussians are
    truncated at ``round(4 sigma)`` px, edges replicated; filters in float32."""

# --- Labels (rust/src/py/labels.rs) ---

def sample_points(
    volume: npt.NDArray[np.float32],
    spacing: tuple[float, float, float],
    origin: tuple[float, float, float],
    n: int,
    seed: int,
    label_map: npt.NDArray[np.uint8] | None = None,
    label: int | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """``(n, 3)`` bone-frame points drawn proportional to attenuation, and their labels."""

def project_points(
    points: npt.NDArray[np.float32],
    pose: npt.NDArray[np.float64],
    sdd: float,
    pixel_spacing: tuple[float, float],
    shape: tuple[int, int],
    principal_point: tuple[float, float],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """``(uv (N, 2), depth (N,), pixel (N,))``; pixel is -1 outside the image."""

def positive_sets(
    points: npt.NDArray[np.float32],
    poses: npt.NDArray[np.float64],
    sdd: float,
    pixel_spacing: tuple[float, float],
    shape: tuple[int, int],
    principal_point: tuple[float, float],
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """CSR ``(indptr (B*H*W + 1,), indices)`` of every pixel's positive set."""

# --- PnP (rust/src/py/pnp.rs) ---
# Arrays are float64, C-contiguous (kneereg.pnp converts once). points_2d: (N, 2)
# pixels (u, v); points_3d: (N, 3) bone frame, mm; K: (3, 3) zero-skew intrinsics.
# The result dict holds: success (bool), reason (str), pose ((4, 4) bone -> reference
# camera), inliers ((N,) bool, views concatenated), covariance ((6, 6) over
# (w_x, w_y, w_z, t_x, t_y, t_z) in the reference camera frame, or None), stats (dict:
# iterations, hypotheses, local_optimizations, refine_iterations, num_inliers,
# inlier_ratio, score, time_s).

# --- feature matching (rust/src/py/matching.rs) ---

def match_features(
    pixel_features: npt.NDArray[np.float32],
    point_features: npt.NDArray[np.float32],
    mutual: bool = False,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32], npt.NDArray[np.int64] | None]:
    """Rows ``(P, d)`` and ``(N, d)`` (d <= 64): each pixel's highest-dot-product point
    ``(P,)``, its score ``(P,)``, and with ``mutual`` each point's best pixel ``(N,)``
    (-1 if P = 0). Ties keep the lowest index, as ``numpy.argmax``."""

def solve_pnp(
    points_2d: npt.NDArray[np.float64],
    points_3d: npt.NDArray[np.float64],
    K: npt.NDArray[np.float64],
    weights: npt.NDArray[np.float64] | None = None,
    *,
    threshold: float = 2.0,
    confidence: float = 0.999,
    min_iterations: int = 50,
    max_iterations: int = 10000,
    seed: int = 0,
    local_optimization: bool = True,
    refine: bool = True,
    loss: str = "huber",
    loss_scale: float | None = None,
    refine_iterations: int = 50,
    min_inliers: int = 6,
    sprt: bool = True,
    num_threads: int | None = None,
) -> dict[str, Any]:
    """LO-RANSAC (P3P hypotheses, parallel MSAC + SPRT) then robust LM; see kneereg.pnp."""

def solve_pnp_multiview(
    views: list[
        tuple[
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64],
            npt.NDArray[np.float64] | None,
        ]
    ],
    *,
    threshold: float = 2.0,
    confidence: float = 0.999,
    min_iterations: int = 50,
    max_iterations: int = 10000,
    seed: int = 0,
    local_optimization: bool = True,
    refine: bool = True,
    loss: str = "huber",
    loss_scale: float | None = None,
    refine_iterations: int = 50,
    min_inliers: int = 6,
    sprt: bool = True,
    num_threads: int | None = None,
) -> dict[str, Any]:
    """Views ``(points_2d, points_3d, K, T_view_ref (4, 4) ref camera -> view camera, weights | None)``."""

def epnp(
    points_2d: npt.NDArray[np.float64],
    points_3d: npt.NDArray[np.float64],
    K: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """EPnP with Gauss-Newton on the betas: (4, 4) bone -> camera (non-coplanar, N >= 4)."""

def p3p(
    bearings: npt.NDArray[np.float64],
    points: npt.NDArray[np.float64],
) -> npt.NDArray[np.float64]:
    """All real Lambda-Twist P3P poses, (S, 4, 4) with S <= 4; rows are bearings / points."""
