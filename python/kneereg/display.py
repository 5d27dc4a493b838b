"""The radiograph's display map: a power law ``image ~ attenuation ** gamma`` estimated
from a DRR at an approximate pose and undone before the last refinement pass
(:meth:`kneereg.schedule.RefinementSchedule._refine_linearized`)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .drr import render_drr
from .geometry import Pose, Projector
from .refine import _as_fixed, _as_views, _drr, _roi, _static_drr, _volumes
from .similarity import _zscore
from .volume import Volume

__all__ = ["GAMMA_GRID", "estimate_display_gamma", "linearize_display"]


GAMMA_GRID: np.ndarray = np.geomspace(0.25, 4.0, 49)
"""Display exponents :func:`estimate_display_gamma` tries (ratio ~1.06 apart)."""


def linearize_display(image: np.ndarray, gamma: float) -> np.ndarray:
    """Undo a power-law display map: ``((image - min) / (max - min)) ** (1 / gamma)``.

    A radiograph shown as ``(L / L_max) ** gamma`` (``L`` the line integral) becomes
    ``L / L_max`` again; ``gamma = 1`` only rescales. Returns float64 ``(H, W)``.
    """
    a = np.asarray(image, dtype=np.float64)
    if a.ndim != 2 or not np.isfinite(a).all():
        raise ValueError(f"image: expected a finite (H, W) array, got shape {a.shape}")
    if not (np.isfinite(gamma) and gamma > 0):
        raise ValueError(f"gamma: expected a display exponent > 0, got {gamma!r}")
    return _unit_range(a, "image") ** (1.0 / float(gamma))


def _unit_range(a: np.ndarray, name: str) -> np.ndarray:
    """``(a - min) / (max - min)``; a flat image has no display map."""
    lo, hi = float(a.min()), float(a.max())
    if hi <= lo:
        raise ValueError(f"{name}: flat, no display map to estimate or undo")
    return (a - lo) / (hi - lo)


def estimate_display_gamma(
    images: np.ndarray | Sequence[np.ndarray],
    volume: Volume,
    pose: Pose | np.ndarray,
    projectors: Projector | Sequence[Projector],
    view_poses: Sequence[Pose | np.ndarray] | None = None,
    *,
    context: Volume | None = None,
    psf_px: float = 0.0,
    roi_margin_mm: float = 30.0,
    grid: Sequence[float] | None = None,
    fixed: Sequence[tuple[Volume, Pose | np.ndarray]] | None = None,
) -> float:
    """The power-law display map of radiograph(s), from a DRR at an approximate pose.

    Picks the ``gamma`` in ``grid`` (:data:`GAMMA_GRID`) whose
    :func:`linearize_display` image correlates best (intensity NCC over the bone's
    region of interest, all views pooled) with the DRR of ``volume`` (+ ``context``,
    blurred by ``psf_px``, plus the ``fixed`` volumes at their poses as in
    :func:`refine_pose`) at ``pose`` -- the DRR is attenuation, so the right gamma
    makes the relation linear. The pose matters, so estimate it at a refined pose (the
    registrar does). Why: a display map bends the bone's edge profiles, and local
    gradient NCC cannot follow a gain that jumps with the attenuation at an edge
    (measurements: docs/registration.md).
    """
    ims, projs, views = _as_views(images, projectors, view_poses)
    T = (pose if isinstance(pose, Pose) else Pose.from_matrix(pose)).matrix
    _, bone_vol, vols = _volumes(volume, context)
    statics = _as_fixed(fixed)
    xs, ys = [], []
    for j, (a, p, V) in enumerate(zip(ims, projs, views)):
        drr = _drr(vols, (V @ T)[None], p, float(psf_px), background=_static_drr(statics, V, p))[0]
        roi = _roi(np.asarray(render_drr(bone_vol, Pose.from_matrix(V @ T), p)), p, roi_margin_mm)
        xs.append(_unit_range(a, f"images[{j}]")[roi])
        ys.append(drr[roi])
    x, y = np.concatenate(xs), np.concatenate(ys)
    zy, ok = _zscore(y[None])
    if not ok[0]:
        raise ValueError("the DRR is flat inside the region of interest: no display map to estimate")
    g = np.asarray(GAMMA_GRID if grid is None else grid, dtype=np.float64)
    zx, okx = _zscore(x[None] ** (1.0 / g[:, None]))  # (G, M): one linearised image per exponent
    scores = np.where(okx, zx @ zy[0], -np.inf)
    return float(g[int(np.argmax(scores))])
