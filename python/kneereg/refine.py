"""Intensity refinement of a bone pose: maximise DRR-to-radiograph similarity.

After the global (correspondence + PnP) solve, :func:`refine_pose` polishes the 6-DoF
pose by maximising an intensity similarity between the radiograph(s) and DRRs of the
bone volume rendered by the Rust core, coarse to fine, for one view or several views
jointly (their relative poses known).

**Similarity.** What is maximised is one of :mod:`kneereg.similarity`'s affine-invariant
similarities (``"gradncc"`` by default, ``"lgradncc"`` in the registrar), over a region
of interest around the bone's projected silhouette (``roi_margin_mm``) fixed per
pyramid level, so the objective does not change while a level is optimised.

**Context.** ``context`` is attenuation rendered with the bone and moving with it --
the CT's soft tissue around the bone (:func:`kneereg.data.bone.tissue_context`) -- so
the DRR shows what the radiograph shows there; the region of interest and the rotation
centre stay the bone's. With it, what is left unmodelled is the other bones (which move
on their own), the display map and noise; ``psf_px`` models the detector's blur. ``fixed`` adds attenuation at
poses of its own -- the other bones, placed by refining each of them with this bone
held (the registrar's ``other_bones``) -- rendered once per level and added to every
DRR: once the display map is undone and the blur modelled, the other bones are the
largest remaining mismatch (measurements: docs/registration.md).

**What limits single-view depth.** A 1 mm depth error changes the femur's projected
size by ~0.05 px, so any model mismatch at that scale (the other bones, the display map,
unmodelled detector blur) becomes mm of depth; photon noise is not the limit, and the
coarse levels' depth optimum is biased. A second view is what removes it today;
``fix_depth`` helps when the start's depth is already good.

**What the single-view error is made of.** The display map, the other bones, detector
blur and noise each cost precision, and each is removed by modelling it (``psf_px``,
:func:`~kneereg.display.linearize_display` with :func:`~kneereg.display.estimate_display_gamma`, ``fixed``); the blur is
a calibrated input, not a default, since estimating it from the image was biased by
the pose error (diagnosis and table: docs/registration.md).

**Objective as least squares.** With ``z(x) = (x - mean x) / ||x - mean x||`` over the
masked pixels, ``NCC(a, b) = <z(a), z(b)>`` and ``||z(a) - z(b)||^2 = 2 (1 - NCC)``.
The residual ``r(pose) = z(DRR(pose)) - z(image)`` (components weighted so that
``0.5 ||r||^2 = 1 - similarity``, similarity being the mean over components and views)
turns similarity maximisation into a nonlinear least-squares problem, solved by
Levenberg-Marquardt.

**Parameterisation.** A step ``p = (rho * w, d)`` (six numbers, all in mm) rotates the
bone by ``exp(w)`` about its attenuation-weighted centroid, axes in the reference
camera frame, and moves that centroid by ``d`` mm in the camera frame;
``rho`` is the bone's RMS radius, so a unit of either kind moves bone points by about
1 mm. Rotation and translation then decouple and the damping is isotropic.

**Jacobian: central differences of batched renders** (default). The 12 probes render
in one batch; forward differences' bias stalled LM near the optimum. The difference step
(a level's pixel footprint at the bone) smooths the cost like the pyramid does.
``jacobian="analytic"`` renders the DRR's derivative in one pass instead
(:func:`~kneereg.drr.render_drr_jacobian`) and differences only the features along it:
fewer renders, slightly less precise two-view optima, so it is what tracked frames use,
not the default. On the
finest level the Jacobian is reused while the LM gain ratio stays > 0.5, so most fine
iterations cost 3 renders (the damped candidates) instead of 15. A step below ``xtol``
ends a level only when its gain ratio is below 2: the secant Jacobian underestimates
the fine level's sharp valley (timings and measurements: docs/registration.md).

**Result.** :class:`RefineResult` reports the similarity before and after (on the same
finest-level pixels), whether it improved, iterations and time per level, and falls
back to the initial pose with ``success=False`` and a reason when the similarity did
not improve -- it never reports a worse pose as a success. ``min_similarity`` adds an
absolute acceptance threshold (useful for bone-only images, where the truth scores
~1).

Example:
    >>> import numpy as np, kneereg
    >>> from kneereg.refine import refine_pose
    >>> vol = kneereg.Volume(np.pad(np.ones((8, 12, 20), np.float32), 4) * 0.03, 2.0)
    >>> proj = kneereg.Projector(shape=(64, 64), pixel_spacing=(3.2, 3.2))
    >>> truth = kneereg.Pose.canonical_view(20.0)
    >>> img = kneereg.render_drr(vol, truth, proj)
    >>> start = kneereg.Pose.from_axis_angle([0.03, 0.0, 0.02], [2.0, -1.0, 0.0]) @ truth
    >>> res = refine_pose(img, vol, start, proj)
    >>> res.improved
    True
"""

from __future__ import annotations

import numbers
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy import ndimage

from .drr import DRR_METHODS, DrrMethod, render_drr, render_drr_jacobian, view_directions
from .geometry import Pose, Projector, rotation_matrix
from .similarity import _EPS_STD, SIMILARITIES, Similarity, _check_local_sigma, _Features, _gauss, _resample, similarity
from .volume import Volume
from .volume_cache import _key as _cache_key
from .volume_cache import derived

__all__ = ["RefineResult", "refine_pose", "SIMILARITIES", "JACOBIANS", "similarity", "bone_contrast"]

JACOBIANS = ("central", "analytic")
"""How :func:`refine_pose` differentiates the similarity (its ``jacobian``)."""


_MIN_VISIBLE = 0.5  # share of bone points that must project into the image


@dataclass
class RefineResult:
    """Outcome of :func:`refine_pose`.

    Attributes:
        pose: bone -> reference camera; the refined pose, or ``initial_pose`` when the
            refinement failed or did not improve the similarity.
        success: the returned pose is a refined one that improved the similarity (and
            passed ``min_similarity``); False means ``pose is initial_pose`` or the input
            could not be refined, see ``reason``.
        reason: a short human-readable explanation.
        similarity_before, similarity_after: similarity (mean over views, in [-1, 1]) at
            the initial (or ``baseline_pose``) and at the refined pose, on the same
            pixels of the last level run; NaN when it could not be evaluated.
        improved: ``similarity_after > similarity_before``.
        iterations: LM iterations summed over levels.
        iterations_per_level, time_per_level: per pyramid level (s).
        time: total wall time (s).
        renders: DRRs rendered (all levels, views, batch entries).
        initial_pose, refined_pose: the start and the optimiser's end point (the latter
            even when it was rejected).
    """

    pose: Pose
    success: bool
    reason: str
    similarity_before: float
    similarity_after: float
    improved: bool
    iterations: int = 0
    iterations_per_level: tuple[int, ...] = ()
    time_per_level: tuple[float, ...] = ()
    time: float = 0.0
    renders: int = 0
    initial_pose: Pose | None = None
    refined_pose: Pose | None = None
    levels: tuple[float, ...] = ()
    history: list[float] = field(default_factory=list)


# ----------------------------------------------------------------------------- input


def _as_list(x, kind: type, name: str) -> list:
    if isinstance(x, kind):
        return [x]
    if isinstance(x, (list, tuple)) and x and all(isinstance(v, kind) for v in x):
        return list(x)
    raise ValueError(f"{name}: expected a {kind.__name__} or a non-empty list of them, got {type(x).__name__}")


def _as_images(images) -> list[np.ndarray]:
    if isinstance(images, np.ndarray) and images.ndim == 2:
        ims = [images]
    elif isinstance(images, np.ndarray) and images.ndim == 3:
        ims = list(images)
    elif isinstance(images, (list, tuple)) and images:
        ims = [np.asarray(a) for a in images]
    else:
        raise ValueError(f"images: expected an (H, W) array, a (V, H, W) array or a list of (H, W) arrays, got {type(images).__name__}")
    out = []
    for i, a in enumerate(ims):
        a = np.asarray(a)
        if a.ndim != 2 or a.size == 0:
            raise ValueError(f"images[{i}]: expected a non-empty (H, W) array, got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise ValueError(f"images[{i}]: expected real numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
        if not np.isfinite(a).all():
            raise ValueError(f"images[{i}]: contains NaN or inf")
        if np.ptp(a) <= _EPS_STD * max(1.0, float(np.abs(a).max())):
            raise ValueError(f"images[{i}]: the image is flat (all values {a.flat[0]:.6g}); nothing to register to")
        out.append(a)
    return out


def _as_views(images, projectors, view_poses) -> tuple[list[np.ndarray], list[Projector], list[np.ndarray]]:
    """Images, one projector per image (one given: shared) of the image's shape, and
    the views' poses (identity for one image)."""
    ims = _as_images(images)
    projs = _as_list(projectors, Projector, "projectors")
    if len(projs) == 1 and len(ims) > 1:
        projs = projs * len(ims)
    if len(projs) != len(ims):
        raise ValueError(f"projectors: expected one per image ({len(ims)}), got {len(projs)}")
    for i, (a, p) in enumerate(zip(ims, projs)):
        if a.shape != p.shape:
            raise ValueError(f"images[{i}]: shape {a.shape} differs from its projector's (H, W) = {p.shape}")
    return ims, projs, _as_view_poses(view_poses, len(ims))


def _as_view_poses(view_poses, n: int) -> list[np.ndarray]:
    if view_poses is None:
        if n != 1:
            raise ValueError(f"view_poses: required for {n} views (the (4, 4) reference camera -> view camera of each)")
        return [np.eye(4)]
    vp = [view_poses] if isinstance(view_poses, Pose) else list(view_poses) if isinstance(view_poses, (list, tuple)) else list(np.asarray(view_poses, dtype=float).reshape(-1, 4, 4))
    if len(vp) != n:
        raise ValueError(f"view_poses: expected {n} (one per image), got {len(vp)}")
    return [v.matrix if isinstance(v, Pose) else Pose.from_matrix(v).matrix for v in vp]


def _as_masks(mask, shapes: list[tuple[int, int]]) -> list[np.ndarray | None]:
    if mask is None:
        return [None] * len(shapes)
    ms = [mask] if isinstance(mask, np.ndarray) and mask.ndim == 2 else list(mask)
    if len(ms) != len(shapes):
        raise ValueError(f"mask: expected {len(shapes)} masks (one per image), got {len(ms)}")
    out: list[np.ndarray | None] = []
    for i, (m, s) in enumerate(zip(ms, shapes)):
        if m is None:
            out.append(None)
            continue
        m = np.asarray(m, dtype=bool)
        if m.shape != s:
            raise ValueError(f"mask[{i}]: expected the image shape {s}, got {m.shape}")
        if m.sum() < 16:
            raise ValueError(f"mask[{i}]: selects {int(m.sum())} pixels; need at least 16")
        out.append(m)
    return out


def _per_level(x, n: int, name: str) -> list:
    vals = list(x) if isinstance(x, (list, tuple)) else [x] * n
    if len(vals) != n:
        raise ValueError(f"{name}: expected one value or {n} (one per level), got {len(vals)}")
    return vals


# ------------------------------------------------------------------------ geometry


@dataclass
class _Bone:
    """The bone's geometry for the parameterisation and the visibility checks."""

    centroid: np.ndarray  # (3,) bone frame, attenuation-weighted, mm
    radius: float  # RMS distance of voxels from the centroid (weighted), mm
    points: np.ndarray  # (N, 3) bone frame, mm: a subsample of occupied voxel centres


def _nonzero_box(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lo, hi)``: the index box (``hi`` exclusive) of ``mask``'s True voxels, or None
    -- from its three axis projections, far cheaper than listing the voxels."""
    lo, hi = [], []
    for ax in range(mask.ndim):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(mask.ndim) if a != ax)))
        if hit.size == 0:
            return None
        lo.append(hit[0])
        hi.append(hit[-1] + 1)
    return np.array(lo), np.array(hi)


def _bone(volume: Volume, max_points: int = 2000) -> _Bone:
    d = volume.data
    box = _nonzero_box(d > 0)
    if box is None:
        raise ValueError("volume: every voxel is zero; there is no bone to render")
    sub = d[tuple(slice(a, b) for a, b in zip(*box))]
    idx = np.argwhere(sub > 0)
    w = sub[tuple(idx.T)].astype(np.float64)
    pts = volume.origin + (idx + box[0]) * volume.spacing  # (N, 3)
    c = (pts * w[:, None]).sum(0) / w.sum()
    radius = float(np.sqrt((((pts - c) ** 2).sum(1) * w).sum() / w.sum()))
    step = max(1, len(pts) // max_points)
    return _Bone(c, max(radius, float(volume.spacing.max())), pts[::step])


def _crop(volume: Volume) -> Volume:
    """The smallest sub-grid holding every non-zero voxel (+1 voxel): same DRRs, less
    empty space for the rays to cross."""
    box = _nonzero_box(volume.data != 0)
    if box is None:
        raise ValueError("volume: every voxel is zero; nothing to crop to")
    lo = np.maximum(box[0] - 1, 0)
    hi = np.minimum(box[1] + 1, volume.shape)
    sl = tuple(slice(a, b) for a, b in zip(lo, hi))
    return Volume(np.ascontiguousarray(volume.data[sl]), tuple(volume.spacing), volume.origin + lo * volume.spacing)


def _step_pose(T: np.ndarray, p: np.ndarray, bone: _Bone) -> np.ndarray:
    """``T`` (4, 4) moved by ``p = (rho w, d)``: rotate by exp(w) about the bone
    centroid (camera axes), then translate the centroid by ``d`` mm."""
    R, t = T[:3, :3], T[:3, 3]
    Rw = rotation_matrix(p[:3] / bone.radius)
    centre = R @ bone.centroid + t
    out = np.eye(4)
    out[:3, :3] = Rw @ R
    out[:3, 3] = centre + p[3:] - out[:3, :3] @ bone.centroid
    return out


def _visible_share(bone: _Bone, T: np.ndarray, projector: Projector) -> float:
    """The share of the bone's points that pose ``T`` puts in view (:meth:`Projector.in_view`)."""
    return float(projector.in_view(bone.points @ T[:3, :3].T + T[:3, 3]).mean())


# ----------------------------------------------------------------------- objective


@dataclass
class _LevelView:
    projector: Projector  # the level's detector grid
    view: np.ndarray  # (4, 4) reference camera -> this view's camera
    features: _Features
    target: np.ndarray  # (M,) weighted z-scored features of the image
    render_projector: Projector | None = None  # render here and _resample onto ``projector`` (None: render on it)
    psf: float = 0.0  # detector blur (Gaussian sigma, pixels of the render grid) applied to the DRR
    psf_counts: bool = True  # blur the photon counts exp(-L) (the detector's physics), else L
    background: np.ndarray | None = None  # (h, w) line integrals on the render grid of what does not move with the bone
    render_mask: np.ndarray | None = None  # (h, w) pixels rendered on the level's own grid (the rest reach no feature); None: all
    method: DrrMethod = "siddon"  # the moving volumes' DRR method (:func:`~kneereg.drr.render_drr`)
    slab_rays: np.ndarray | None = None  # "slabs": the level's start pose's rays, one stack for all its renders

    def drr(self, volumes: list[Volume], poses: np.ndarray) -> np.ndarray:
        """``(B, h, w)`` DRRs (summed over ``volumes``: line integrals add) of ``(B, 4,
        4)`` reference-camera poses on the level's grid, through the same resampling as
        the image when ``render_projector`` is set."""
        proj = self.projector if self.render_projector is None else self.render_projector
        out = _drr(volumes, self.view @ poses, proj, self.psf, self.psf_counts, self.background, method=self.method, slab_rays=self.slab_rays)  # blurred on the render grid, like the detector
        return out if self.render_projector is None else _resample(out, self.projector.shape)

    def drr_features(self, volumes: list[Volume], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The features of :meth:`drr`'s images, their validity and, on the level's own
        grid, the unblurred DRRs they came from (the detector blur is left to the
        features' fused kernel there; None otherwise)."""
        if self.render_projector is not None:
            return (*self.features(self.drr(volumes, poses)), None)
        raw = _drr(volumes, self.view @ poses, self.projector, 0.0, background=self.background, mask=self.render_mask, method=self.method, slab_rays=self.slab_rays)
        return (*self.features(raw, psf=self.psf, psf_counts=self.psf_counts), raw)


def _drr(volumes: list[Volume], poses: np.ndarray, projector: Projector, psf: float = 0.0, counts: bool = True, background: np.ndarray | None = None,
         mask: np.ndarray | None = None, method: DrrMethod = "siddon", slab_rays: np.ndarray | None = None) -> np.ndarray:
    """``(B, h, w)`` DRRs of ``(B, 4, 4)`` camera poses summed over ``volumes`` (line
    integrals add) plus the static ``background`` line integrals, blurred by the
    detector's ``psf`` (pixels; of ``exp(-L)`` when ``counts``); the volumes rendered
    by ``method`` on ``mask``'s pixels only (:func:`~kneereg.drr.render_drr`, its
    ``slab_rays`` for ``"slabs"``)."""
    T = np.ascontiguousarray(poses)
    rays = slab_rays if method == "slabs" else None
    out = np.asarray(render_drr(volumes[0], T, projector, method=method, mask=mask, slab_rays=rays), dtype=np.float64)
    for v in volumes[1:]:
        out = out + np.asarray(render_drr(v, T, projector, method=method, mask=mask, slab_rays=rays), dtype=np.float64)
    if background is not None:
        out = out + background
    if psf > 0:
        out = -np.log(_gauss(np.exp(-out), psf)) if counts else _gauss(out, psf)
    return out


class _Objective:
    """Residuals of a batch of reference-camera poses over all views of one level."""

    def __init__(self, volumes: list[Volume], views: list[_LevelView]):
        self.volumes = volumes
        self.views = views
        self.renders = 0
        self._last: tuple[np.ndarray, list] = (np.empty((0, 4, 4)), [])  # the last batch's poses and DRRs per view

    def residuals(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(B, M_total)`` residuals and ``(B,)`` validity (DRR not flat on the mask)."""
        res, ok, raws = [], np.ones(len(poses), dtype=bool), []
        for lv in self.views:
            f, good, raw = lv.drr_features(self.volumes, poses)
            self.renders += len(poses)
            res.append(f - lv.target)
            raws.append(raw)
            ok &= good
        self._last = (np.array(poses, copy=True), raws)
        return np.concatenate(res, axis=1), ok

    def _raw_at(self, T: np.ndarray, j: int) -> np.ndarray:
        """View ``j``'s unblurred DRR at ``T``: from the last batch if it held ``T``."""
        poses, raws = self._last
        for b in range(len(poses)):
            if raws and raws[j] is not None and np.array_equal(poses[b], T):
                return raws[j][b]
        lv = self.views[j]
        self.renders += 1
        return _drr(self.volumes, (lv.view @ T)[None], lv.projector, 0.0, background=lv.background, mask=lv.render_mask, method=lv.method, slab_rays=lv.slab_rays)[0]

    def linearizable(self) -> bool:
        """Whether :meth:`linearized` applies: every view rendered on its own grid."""
        return all(lv.render_projector is None for lv in self.views)

    def linearized(self, T: np.ndarray, steps: np.ndarray, bone: _Bone) -> tuple[np.ndarray, np.ndarray]:
        """Residuals of the DRRs at ``T`` moved to first order by each of ``steps`` (``(B,
        6)``, :func:`_step_pose`'s parameters): one render and one derivative render
        (:func:`~kneereg.drr.render_drr_jacobian`) per view instead of ``B`` renders."""
        res, ok = [], np.ones(len(steps), dtype=bool)
        for j, lv in enumerate(self.views):
            P = lv.view @ T
            raw = self._raw_at(T, j)
            J = sum(np.asarray(render_drr_jacobian(_zero_border(v), P, lv.projector, bone.centroid, mask=lv.render_mask), dtype=np.float64) for v in self.volumes)
            Rv = lv.view[:3, :3]
            A = np.zeros((6, 6))
            A[:3, :3], A[3:, 3:] = Rv / bone.radius, Rv  # reference-camera (rho w, d) -> this view's (w, d)
            Jp = np.einsum("jhw,jk->khw", J, A)
            f, good = lv.features(raw[None] + np.einsum("bk,khw->bhw", steps, Jp), psf=lv.psf, psf_counts=lv.psf_counts)
            self.renders += 1  # the derivative pass
            res.append(f - lv.target)
            ok &= good
        return np.concatenate(res, axis=1), ok


def _reach_mask(roi: np.ndarray, reach: int) -> np.ndarray | None:
    """The pixels within ``reach`` (along rows and columns: the filters' square support)
    of ``roi``: the only ones whose DRR values reach its features, so the only ones a
    level renders. None when that is every pixel."""
    m = ndimage.maximum_filter(np.asarray(roi, dtype=bool), size=2 * reach + 1, mode="constant", cval=False)
    return None if m.all() else m


def _zero_border(v: Volume) -> Volume:
    """``v`` with a border of zero voxels (cached): the renderers treat the world outside
    the box as empty, and the derivative pass assumes rays enter and leave through
    zeros, so a volume cut at its faces (a soft-tissue box, a shaft cut by the CT) gets
    the step at its faces in its derivative too."""
    def pad() -> Volume:
        return Volume(np.pad(v.data, 1), tuple(v.spacing), v.origin - v.spacing)

    return derived("zero_border", (v,), pad)


def _cost(r: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``0.5 ||r||^2 = 1 - similarity`` per row; +inf where the DRR was flat."""
    return np.where(ok, 0.5 * np.einsum("bm,bm->b", r, r), np.inf)


def _roi(drr: np.ndarray, projector: Projector, margin_mm: float) -> np.ndarray:
    """Pixels within ``margin_mm`` (detector mm) of the DRR's silhouette."""
    sil = drr > 1e-3 * float(drr.max())
    if not sil.any():
        return np.ones(drr.shape, dtype=bool)
    dist = ndimage.distance_transform_edt(~sil, sampling=(projector.pixel_spacing[1], projector.pixel_spacing[0]))
    return dist <= margin_mm


# ----------------------------------------------------------------------------- API


def _check_psf(psf_px: float) -> float:
    try:
        v = float(psf_px)
    except (TypeError, ValueError):
        v = float("nan")
    if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"psf_px: expected the detector blur as a Gaussian sigma >= 0 (pixels), got {psf_px!r}")
    return v


def bone_contrast(volume: Volume, tissue_mu: float = 0.02) -> Volume:
    """The bone's attenuation in excess of the tissue around it: ``max(mu - tissue_mu,
    0)`` on the bone's (non-zero) voxels.

    In a radiograph the bone sits in soft tissue, so what shows is its contrast
    *against tissue*: marrow (~water) is nearly invisible and the cortex dominates. A
    DRR of the plain bone-masked attenuation (bone against air) has the marrow filled
    in, a pattern no affine intensity map turns into the radiograph's, which biases
    single-view refinement in depth (measurements: docs/registration.md).
    ``tissue_mu`` defaults to ``kneereg.io.ct.MU_WATER``.
    """
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    if not (np.isfinite(tissue_mu) and tissue_mu >= 0):
        raise ValueError(f"tissue_mu: expected a finite value >= 0 (1/mm), got {tissue_mu!r}")
    d = np.clip(volume.data - np.float32(tissue_mu), 0, None)
    return Volume(d.astype(np.float32), tuple(volume.spacing), volume.origin)


def refine_pose(
    images: np.ndarray | Sequence[np.ndarray],
    volume: Volume,
    init_pose: Pose | np.ndarray,
    projectors: Projector | Sequence[Projector],
    view_poses: Sequence[Pose | np.ndarray] | None = None,
    *,
    similarity: Similarity = "gradncc",
    local_sigma: float | Sequence[float] = 2.0,
    levels: Sequence[float] = (0.25, 0.5, 1.0),
    max_iters: int | Sequence[int] = (20, 12, 6),
    blur: float | Sequence[float] = (1.0, 1.0, 0.5),
    mask: np.ndarray | Sequence[np.ndarray | None] | None = None,
    roi_margin_mm: float | None = 30.0,
    min_similarity: float | None = None,
    volume_pyramid: bool = True,
    pyramid_voxel: float = 0.5,
    fix_depth: bool | Sequence[bool] = False,
    area_drr: bool = False,
    context: Volume | None = None,
    psf_px: float = 0.0,
    psf_counts: bool = True,
    diff_step: float | Sequence[float] = 1.0,
    xtol: float = 0.02,
    ftol: float = 1e-7,
    level_range: tuple[int, int] | None = None,
    baseline_pose: Pose | np.ndarray | None = None,
    fixed: Sequence[tuple[Volume, Pose | np.ndarray]] | None = None,
    restarts_deg: float = 0.0,
    restart_rounds: int = 1,
    jacobian: str = "central",
    candidates: int = 3,
    render_method: DrrMethod = "siddon",
) -> RefineResult:
    """Refine a bone pose by maximising the similarity of radiograph(s) and DRRs.

    Args:
        images: ``(H, W)`` radiograph, or one per view (a list or ``(V, H, W)``); any
            intensity scale (the similarity is affine-invariant); attenuation-like
            contrast (bone brighter) is expected for ``"ncc"``.
        volume: the bone's attenuation (1/mm), zero outside the bone.
        init_pose: bone -> reference camera start, e.g. the PnP solution.
        projectors: one :class:`Projector` per image (or one for all); each image's
            shape must equal its projector's.
        view_poses: ``(4, 4)`` reference camera -> view camera per image (the first is
            usually the identity); required with several images.
        similarity: ``"ncc"``, ``"gradncc"`` (default; robust to soft tissue),
            ``"ncc+gradncc"`` or ``"lgradncc"`` (local gradient NCC, for whole-knee
            radiographs; see the module doc).
        local_sigma: ``"lgradncc"``'s Gaussian window (pixels of each level; one value
            or one per level).
        levels: detector scale factors, coarse to fine (``Projector.scaled``).
        max_iters: LM iterations per level (one value or one per level).
        blur: Gaussian sigma (pixels of the level) applied to image and DRR per level.
        mask: optional ``(H, W)`` bool per image: pixels to use (e.g. a collimator
            field); intersected with the ROI.
        roi_margin_mm: use only pixels within this distance (detector mm) of the bone's
            projected silhouette, recomputed at the start of each level; None = all.
        min_similarity: if given, a refined pose scoring below it is rejected.
        volume_pyramid: render coarse levels from a block-averaged volume whose voxels
            match the level's pixel footprint at the bone (faster, same image).
        pyramid_voxel: those voxels are at most this share of the rays' spacing at the
            bone (0.5: half a ray spacing; 1: one, a quarter of the voxels, so cheaper
            coarse renders of a large soft-tissue box). A level, the finest too, keeps
            the CT's voxels while that share of its ray spacing is under two voxels.
        fix_depth: per level (or one value), keep the bone centroid's depth (camera z)
            fixed on that level and refine the other five parameters -- for starts
            whose depth is already good (a previous frame, a second modality): the
            coarse levels' depth optimum is biased by what the bone volume does not
            model (see the module doc); from a poor depth (the global solve) it loses
            (measurements: docs/registration.md).
        area_drr: render the coarse levels' DRRs at the images' full resolution and
            area-average them exactly like the images, instead of one ray per coarse
            pixel: the point-sampled coarse DRR's depth optimum sits off even on a
            bone-only DRR. Off by default: it did not change the registrar's results
            and doubles the coarse levels' time (measurements: docs/registration.md).
        context: attenuation rendered with the bone and moving with it, in the bone's
            frame -- the soft tissue around the bone, so that the DRR holds what the
            radiograph holds there (see :func:`kneereg.data.bone.tissue_context`). On
            the bone's voxel lattice and covering it, the bone is added to it (one
            render per pose); otherwise (e.g. coarser voxels) both are rendered and
            summed. The region of interest and the rotation centre stay the bone's.
        psf_px: the detector's blur, a Gaussian sigma in pixels of the full-resolution
            image (0: none). The DRR is blurred like the detector blurs the radiograph
            -- the photon counts ``exp(-L)``, not the line integrals (``psf_counts``)
            -- so at the true pose the DRR is the image's blurred edge profile, not
            a sharp one. A detector property like the pixel size: measure it once (an
            edge phantom) and pass it (measurements: docs/registration.md).
        psf_counts: blur ``exp(-DRR)`` (the detector's physics; needs the DRR in
            attenuation units, i.e. with the ``context``) rather than the DRR itself.
        diff_step: finite-difference step as a share of the level's pixel footprint
            at the bone (mm-equivalent units of the parameterisation); one value or one
            per level.
        xtol: stop a level when the step is below ``xtol`` x footprint.
        ftol: stop a level when the relative cost decrease is below this.
        level_range: run only ``levels[a:b]`` for ``(a, b)`` (per-level options keep
            indexing the whole ``levels``), e.g. ``(0, 2)`` to screen a start on the
            coarse levels and ``(2, 3)`` to finish it; the similarities are then
            measured on level ``b - 1``. None: all levels.
        baseline_pose: the pose the refined one must beat, and the one returned when it
            does not (default ``init_pose``) -- to finish from a screened pose while
            still comparing with, and falling back to, the global solve's.
        fixed: ``(volume, pose)`` pairs (bone -> reference camera) of attenuation that
            the radiograph shows but that does not move with the bone -- the other
            bones at their own poses; rendered once per level and added to every DRR
            (before the detector blur).
        restarts_deg: after the last level, restart it from the pose turned by
            +-this angle about each camera axis through the bone centroid and keep the
            best similarity (0: off) -- the finest level's similarity is rough at the
            scale of a small bone's last degree, and LM stops on its ripples short of
            the optimum (measurements: docs/knee.md).
        restart_rounds: rounds of the six restarts, each from the best pose so far
            (a round that finds nothing better ends them).
        jacobian: ``"central"`` renders the 12 probe poses; ``"analytic"`` renders the
            DRR's derivative in one pass (:func:`~kneereg.drr.render_drr_jacobian`) and
            differences only the similarity features along it, on levels rendered on
            their own grid (``area_drr`` levels keep the probes).
        candidates: damped steps tried per LM iteration: 3 renders damping ``lam *
            {0.1, 1, 10}`` in one batch and keeps the best (capture range from far
            starts); 1 renders the step at ``lam``, damping less after a success and
            more after a failure (a third of the renders, for starts already close,
            such as a tracked frame's).
        render_method: the DRR method of the moving volumes' renders
            (:func:`~kneereg.drr.render_drr`): ``"siddon"`` (exact path lengths, the
            default) or a cheaper march, e.g. ``"slabs"`` (~3x fewer samples, ~3e-3
            relative error; one stack per view and level, sheared along the level's
            start pose's rays). Held bones stay Siddon.

    Returns:
        :class:`RefineResult`; ``result.pose`` is bone -> reference camera.

    Raises:
        ValueError: image shape differs from its projector, flat or non-finite image,
            empty volume, inconsistent numbers of images/projectors/view poses/masks.
    """
    t_start = time.perf_counter()
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    ims, projs, views = _as_views(images, projectors, view_poses)
    masks = _as_masks(mask, [a.shape for a in ims])
    if similarity not in SIMILARITIES:
        raise ValueError(f"similarity: expected one of {SIMILARITIES}, got {similarity!r}")
    levels = [float(f) for f in levels]
    if not levels or any(not (0 < f <= 1) for f in levels):
        raise ValueError(f"levels: expected scale factors in (0, 1], got {levels!r}")
    iters = [int(i) for i in _per_level(max_iters, len(levels), "max_iters")]
    blurs = [float(b) for b in _per_level(blur, len(levels), "blur")]
    local_sigmas = [_check_local_sigma(s) for s in _per_level(local_sigma, len(levels), "local_sigma")]
    fix_levels = [bool(b) for b in _per_level(fix_depth, len(levels), "fix_depth")]
    hs = [float(h) for h in _per_level(diff_step, len(levels), "diff_step")]
    _check_psf(psf_px)
    if any(not (np.isfinite(h) and h > 0) for h in hs):
        raise ValueError(f"diff_step: expected steps > 0 (shares of a pixel footprint), got {diff_step!r}")
    if not (np.isfinite(restarts_deg) and 0.0 <= restarts_deg <= 30.0):
        raise ValueError(f"restarts_deg: expected an angle in [0, 30] degrees, got {restarts_deg!r}")
    if int(restart_rounds) != restart_rounds or restart_rounds < 0:
        raise ValueError(f"restart_rounds: expected a whole number >= 0, got {restart_rounds!r}")
    if not (isinstance(pyramid_voxel, numbers.Real) and not isinstance(pyramid_voxel, bool) and 0.0 < pyramid_voxel <= 2.0):
        raise ValueError(f"pyramid_voxel: expected a share of the rays' spacing in (0, 2], got {pyramid_voxel!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian: expected one of {JACOBIANS}, got {jacobian!r}")
    if render_method not in DRR_METHODS:
        raise ValueError(f"render_method: expected one of {DRR_METHODS}, got {render_method!r}")
    if candidates not in (1, 3) or isinstance(candidates, bool):
        raise ValueError(f"candidates: expected 1 or 3 damped steps per iteration, got {candidates!r}")
    T0 = (init_pose if isinstance(init_pose, Pose) else Pose.from_matrix(init_pose)).matrix
    init = Pose.from_matrix(T0)
    base = init if baseline_pose is None else (baseline_pose if isinstance(baseline_pose, Pose) else Pose.from_matrix(baseline_pose))
    Tb = base.matrix
    a, b = (0, len(levels)) if level_range is None else (int(level_range[0]), int(level_range[1]))
    if not 0 <= a < b <= len(levels):
        raise ValueError(f"level_range: expected (a, b) with 0 <= a < b <= {len(levels)} (the number of levels), got {level_range!r}")

    bone, bone_vol, vols = _volumes(volume, context)
    statics = _as_fixed(fixed)

    def fail(reason: str, before: float = float("nan")) -> RefineResult:
        return RefineResult(base, False, reason, before, float("nan"), False, time=time.perf_counter() - t_start, initial_pose=init, levels=tuple(levels[a:b]))

    for i, (p, V) in enumerate(zip(projs, views)):
        share = _visible_share(bone, V @ T0, p)
        if share < _MIN_VISIBLE:
            return fail(f"the initial pose puts the bone outside image {i} ({100 * share:.0f}% of it projects inside; need {100 * _MIN_VISIBLE:.0f}%)")

    n_views = len(ims)
    vw = 1.0 / np.sqrt(n_views)  # views weigh equally: similarity = mean over views

    def level_objective(f: float, T: np.ndarray, blur_px: float, local_sigma: float, extra_roi: list[np.ndarray] | None = None) -> tuple[_Objective, list[np.ndarray], float]:
        lps = [p.scaled(f) for p in projs]
        depth = float((T[:3, :3] @ bone.centroid + T[:3, 3])[2])
        foot = max(min(lp.pixel_spacing) for lp in lps) * depth / min(lp.sdd for lp in lps)  # mm at the bone
        area = area_drr and f < 1.0
        lvols, lbone, lstatic = vols, bone_vol, statics
        if volume_pyramid:
            rfoot = foot * f if area else foot  # the rays' spacing at the bone

            def coarse(v: Volume) -> Volume:
                k = max(1, int(np.floor(pyramid_voxel * rfoot / float(v.spacing.min()))))  # voxel <= that share of a ray spacing
                return v if k == 1 else derived(("block_mean", k), (v,), lambda: v.block_mean(k))

            lvols = [coarse(v) for v in vols]
            lbone = lvols[0] if vols[0] is bone_vol else coarse(bone_vol)
            lstatic = [(coarse(v), P) for v, P in statics]
        lviews, rois = [], []
        for j, (a, lp, V, m) in enumerate(zip(ims, lps, views, masks)):
            img = _resample(a, lp.shape)
            keep = np.ones(lp.shape, dtype=bool) if m is None else _resample(m.astype(np.float64), lp.shape) > 0.5
            if roi_margin_mm is not None:
                drr0 = np.asarray(render_drr(lbone, Pose.from_matrix(V @ T), lp))  # the bone's own silhouette
                roi = _roi(drr0, lp, roi_margin_mm)
                if extra_roi is not None:
                    roi |= extra_roi[j]
                keep &= roi
            if keep.sum() < 16:
                raise _Fail(f"view {j}: fewer than 16 usable pixels at level {f}")
            rois.append(keep)
            feats = _Features(similarity, keep, blur_px, vw, local_sigma, compiled=True)
            tgt, ok = feats(img[None])
            if not ok[0]:
                raise _Fail(f"view {j}: the image is flat inside the region of interest at level {f}")
            rproj = projs[j] if area else lp
            bg = _static_drr(lstatic, V, rproj)
            lviews.append(_LevelView(lp, V, feats, tgt[0], projs[j] if area else None, psf_px if area else psf_px * f, psf_counts, bg,
                                     None if area else _reach_mask(keep, feats.reach(psf_px * f)), render_method,
                                     view_directions(V @ T, projs[j] if area else lp) if render_method == "slabs" else None))
        return _Objective(lvols, lviews), rois, foot

    T = T0.copy()
    it_levels: list[int] = []
    t_levels: list[float] = []
    history: list[float] = []
    renders = 0
    try:
        for f, n_it, blur_px, lsig, fix, hstep in list(zip(levels, iters, blurs, local_sigmas, fix_levels, hs))[a:b]:
            t_lvl = time.perf_counter()
            obj, _, foot = level_objective(f, T, blur_px, lsig)
            finest = f == levels[-1]
            # Jacobian reuse only on the finest level: there the start is close, J barely
            # changes and renders are dearest; on coarse levels it cost capture range
            reuse = 0.5 if finest else np.inf
            free = np.array([True] * 5 + [not fix])

            def run_lm(o: _Objective, T1: np.ndarray, hist: list[float]) -> tuple[np.ndarray, int]:
                return _lm(o, T1, bone, n_it, h=hstep * foot, max_step=8.0 * foot, xtol=xtol * foot, ftol=ftol, history=hist, reuse_gain=reuse, free=free,
                           analytic=jacobian == "analytic", candidates=candidates)

            T, n_done = run_lm(obj, T, history)
            renders += obj.renders
            if finest and restarts_deg > 0 and restart_rounds > 0:
                T, n_more, k = _restart(level_objective(f, T, blur_px, lsig)[0], T, bone, restarts_deg, int(restart_rounds), lambda o, T1: run_lm(o, T1, []))
                n_done += n_more
                renders += k
            it_levels.append(n_done)
            t_levels.append(time.perf_counter() - t_lvl)
        # before / after on the same last-level pixels: the union of both poses' ROIs
        last = b - 1
        _, roi_init, _ = level_objective(levels[last], Tb, blurs[last], local_sigmas[last])
        obj, _, _ = level_objective(levels[last], T, blurs[last], local_sigmas[last], extra_roi=roi_init)
        r, ok = obj.residuals(np.stack([Tb, T]))
        renders += obj.renders
        before, after = (1.0 - _cost(r, ok)).tolist()
    except _Fail as e:
        return fail(str(e))

    refined = Pose.from_matrix(T)
    improved = bool(np.isfinite(after) and (not np.isfinite(before) or after > before))
    vis = min(_visible_share(bone, V @ T, p) for p, V in zip(projs, views))
    kept = "kept the initial pose" if baseline_pose is None else "kept the baseline pose"
    if not improved:
        pose, accepted, reason = base, False, f"similarity did not improve ({before:.4f} -> {after:.4f}); {kept}"
    elif vis < _MIN_VISIBLE:
        pose, accepted, reason = base, False, f"the refined pose moves the bone out of the image ({100 * vis:.0f}% inside); {kept}"
    elif min_similarity is not None and after < min_similarity:
        pose, accepted, reason = base, False, f"similarity {after:.4f} below min_similarity {min_similarity}; {kept}"
    else:
        pose, accepted, reason = refined, True, f"similarity improved {before:.4f} -> {after:.4f}"
    res = RefineResult(
        pose, accepted, reason, before, after, improved,
        iterations=int(sum(it_levels)),
        iterations_per_level=tuple(it_levels),
        time_per_level=tuple(t_levels),
        renders=renders,
        initial_pose=init,
        refined_pose=refined,
        levels=tuple(levels[a:b]),
        history=history,
    )
    res.time = time.perf_counter() - t_start
    return res


def _restart(obj: _Objective, T: np.ndarray, bone: _Bone, deg: float, rounds: int,
             lm: Callable[[_Objective, np.ndarray], tuple[np.ndarray, int]]) -> tuple[np.ndarray, int, int]:
    """``T`` or a better pose of ``obj`` (one level, its ROI fixed at ``T``'s): ``lm`` run
    from ``T`` turned by +-``deg`` about each camera axis through the bone centroid,
    for up to ``rounds`` rounds from the best so far. Returns (pose, LM iterations,
    renders)."""
    r, ok = obj.residuals(T[None])
    best = float(_cost(r, ok)[0])
    iters = 0
    w = np.deg2rad(deg) * bone.radius  # _step_pose's rotation parameters are rho * angle
    for _ in range(rounds):
        found = None
        for axis in range(3):
            for sign in (1.0, -1.0):
                p = np.zeros(6)
                p[axis] = sign * w
                try:
                    T1, n = lm(obj, _step_pose(T, p, bone))
                except _Fail:
                    continue
                iters += n
                r, ok = obj.residuals(T1[None])
                c = float(_cost(r, ok)[0])
                if c < best:
                    best, found = c, T1
        if found is None:
            break
        T = found
    return T, iters, obj.renders


def _as_fixed(fixed) -> list[tuple[Volume, np.ndarray]]:
    """``fixed`` as ``[(cropped volume, (4, 4) pose)]``, checked."""
    out = []
    for i, item in enumerate(fixed or ()):
        try:
            v, P = item
        except (TypeError, ValueError):
            raise ValueError(f"fixed[{i}]: expected a (Volume, pose) pair, got {type(item).__name__}") from None
        if not isinstance(v, Volume):
            raise ValueError(f"fixed[{i}]: expected a kneereg.Volume, got {type(v).__name__}")
        if derived("nonfinite", (v,), lambda: not np.isfinite(v.data).all()):
            raise ValueError(f"fixed[{i}]: the volume contains NaN or inf")
        M = (P if isinstance(P, Pose) else Pose.from_matrix(P)).matrix
        crop = derived("fixed", (v,), lambda: _crop(v) if np.any(v.data != 0) else None)
        if crop is not None:
            out.append((crop, M))
    return out


def _volumes(volume: Volume, context: Volume | None) -> tuple[_Bone, Volume, list[Volume]]:
    """The bone's statistics, its cropped volume and the volumes to render for it over
    ``context`` (:func:`_with_context`), from the cache of earlier calls when the same
    Volumes come again (:mod:`kneereg.volume_cache`)."""
    bone = derived("bone", (volume,), lambda: _bone(volume))
    bone_vol = derived("crop", (volume,), lambda: _crop(volume))
    vols = [bone_vol] if context is None else derived("with_context", (bone_vol, context), lambda: _with_context(bone_vol, context))
    return bone, bone_vol, vols


def _static_drr(statics: list[tuple[Volume, np.ndarray]], view: np.ndarray, projector: Projector) -> np.ndarray | None:
    """Line integrals of the static volumes (reference-camera poses) in one view; each
    volume's image comes from :data:`_STATIC_CACHE` when the same volume, pose and grid
    were rendered before (the levels' before / after checks and the other bones' passes
    of one registration render the same held bones again)."""
    if not statics:
        return None
    return sum(_static_one(v, view @ P, projector) for v, P in statics)


_STATIC_CACHE: OrderedDict[tuple, tuple[Volume, np.ndarray]] = OrderedDict()
_STATIC_SIZE = 64  # images (a 128^2 float64 image is 128 kB)
_STATIC_LOCK = threading.Lock()


def _static_one(v: Volume, P: np.ndarray, projector: Projector) -> np.ndarray:
    """One static volume's DRR under camera pose ``P``, cached by the volume's identity
    (the entry holds the Volume, so its id is not reused while cached), the pose's
    exact values and the detector grid. Read-only: callers add it, never write to it."""
    key = (*_cache_key(v), np.ascontiguousarray(P, dtype=np.float64).tobytes(), projector.core_args())
    with _STATIC_LOCK:
        hit = _STATIC_CACHE.get(key)
        if hit is not None:
            _STATIC_CACHE.move_to_end(key)
            return hit[1]
    img = np.asarray(render_drr(v, Pose.from_matrix(P), projector), dtype=np.float64)
    img.setflags(write=False)
    with _STATIC_LOCK:
        _STATIC_CACHE[key] = (v, img)
        while len(_STATIC_CACHE) > _STATIC_SIZE:
            _STATIC_CACHE.popitem(last=False)
    return img


def _with_context(bone: Volume, context: Volume) -> list[Volume]:
    """The volumes to render for ``bone`` over ``context``: one, ``context`` with the bone
    added on its voxels, when both share a voxel lattice and ``context`` covers the bone
    (one render per pose); else both, rendered separately and summed (e.g. a context
    downsampled to coarser voxels than the bone)."""
    if not isinstance(context, Volume):
        raise ValueError(f"context: expected a kneereg.Volume, got {type(context).__name__}")
    if not np.isfinite(context.data).all():
        raise ValueError("context: contains NaN or inf")
    if np.allclose(bone.spacing, context.spacing, rtol=1e-6, atol=1e-9):
        off = (bone.origin - context.origin) / context.spacing
        k = np.round(off).astype(int)
        hi = k + np.asarray(bone.shape)
        if np.allclose(off, k, atol=1e-3) and (k >= 0).all() and (hi <= np.asarray(context.shape)).all():
            d = context.data.astype(np.float32, copy=True)
            d[tuple(slice(a, b) for a, b in zip(k, hi))] += bone.data
            return [Volume(d, tuple(context.spacing), context.origin)]
    return [bone, context]


_LINEAR_STEP = 0.1  # the analytic Jacobian's feature difference, a share of the probe step
_DAMPINGS = np.array([0.1, 1.0, 10.0])  # the three candidates' damping, times lam
_SUCCESS_DAMPING = 0.3  # one candidate: lam after an accepted step
_SMALL_STEP_GAIN = 2.0  # gain ratio below which a step under xtol means converged


class _Fail(Exception):
    """Internal: refinement cannot proceed; becomes ``success=False`` with the reason."""


def _lm(
    obj: _Objective,
    T: np.ndarray,
    bone: _Bone,
    max_iters: int,
    h: float,
    max_step: float,
    xtol: float,
    ftol: float,
    history: list[float],
    lam0: float = 1e-3,
    reuse_gain: float = 0.5,
    free: np.ndarray | None = None,
    analytic: bool = False,
    candidates: int = 3,
) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt on one level; returns the pose and the iterations run.

    An iteration renders the 12 central-difference probes in one batch (when the
    Jacobian is stale), then three damped candidate steps (damping ``lam * {0.1, 1,
    10}``) in a second batch, and keeps the best. The Jacobian is reused for the next
    iteration when the accepted step's gain ratio (actual / predicted decrease) exceeds
    ``reuse_gain``: the model was good, and near the optimum J barely changes, so the
    fine levels mostly cost 3 renders per iteration instead of 15. ``free`` (bool (6,))
    restricts the step to those parameters (the others are neither probed nor moved).
    ``analytic``: the probes are the DRR moved to first order (:meth:`_Objective.linearized`),
    not rendered, where the objective allows it. ``candidates=1``: one damped step per
    iteration, ``lam`` divided by ~3 after a success and multiplied by 10 after a failure.
    """
    r0, ok0 = obj.residuals(T[None])
    if not ok0[0]:
        raise _Fail("the DRR is flat inside the region of interest at the current pose")
    r0 = r0[0]
    c0 = float(0.5 * r0 @ r0)
    history.append(1.0 - c0)
    lam = lam0
    idx = np.flatnonzero(np.ones(6, dtype=bool) if free is None else free)
    k = len(idx)
    eye = np.eye(6)[idx]  # (k, 6): the free parameters' unit steps
    J: np.ndarray | None = None
    hc = h  # the current difference step (shrinks near the optimum, see below)
    fresh = False  # J was computed at the current pose
    n = 0
    for n in range(1, max_iters + 1):
        if J is None:
            # central differences: forward ones are biased by O(h r'') which near the
            # optimum (small r) swamps J^T r -- measured to stall LM at ~2 mm mTRE
            if analytic and obj.linearizable():
                # the DRR moved to first order is smooth in the step: forward differences
                # of the features alone, over a tenth of the probe step
                eps = _LINEAR_STEP * hc
                rp, okp = obj.linearized(T, eps * eye, bone)
                J = ((rp - r0[None]) / eps).T
            else:
                probes = np.stack([_step_pose(T, sg * hc * e, bone) for sg in (1.0, -1.0) for e in eye])  # (2k, 4, 4)
                rp, okp = obj.residuals(probes)
                J = ((rp[:k] - rp[k:]) / (2 * hc)).T  # (M, k)
            if not okp.all():
                raise _Fail("the bone leaves the region of interest under a small perturbation")
            fresh = True
        g = J.T @ r0
        H = J.T @ J
        d = np.diag(H) + 1e-12 * np.trace(H)
        lams = lam * (_DAMPINGS if candidates == 3 else np.ones(1))
        steps = []
        for lm in lams:
            try:
                s = np.linalg.solve(H + lm * np.diag(d), -g)
            except np.linalg.LinAlgError:
                s = np.where(d > 0, -g / np.maximum(d * (1.0 + lm), 1e-300), 0.0)  # a parameter without effect does not move
            ns = np.linalg.norm(s)
            steps.append(s * min(1.0, max_step / ns) if ns > 0 else s)
        cand = np.stack([_step_pose(T, s @ eye, bone) for s in steps])
        rc, okc = obj.residuals(cand)
        costs = _cost(rc, okc)
        b = int(np.argmin(costs))
        if costs[b] < c0:
            s = steps[b]
            predicted = -(g @ s) - 0.5 * s @ H @ s
            gain = (c0 - costs[b]) / predicted if predicted > 0 else 0.0
            dec = (c0 - costs[b]) / max(c0, 1e-12)
            T, r0, c0 = cand[b], rc[b], float(costs[b])
            lam = float(max(lams[b] * (1.0 if candidates == 3 else _SUCCESS_DAMPING), 1e-7))
            history.append(1.0 - c0)
            # a small step ends the level only where the quadratic model predicted its
            # decrease: a tiny step that removes far more (gain ratio >> 1) is the secant
            # Jacobian (h = one footprint) underestimating a sharp valley, not
            # convergence -- stopping there left 0.2-0.5 mm on noise-free images
            if dec < ftol or (np.linalg.norm(s) < xtol and gain < _SMALL_STEP_GAIN):
                break
            fresh = False
            if gain < reuse_gain:
                J = None
            elif gain > _SMALL_STEP_GAIN and np.linalg.norm(s) < 0.25 * hc and hc > h / 8:
                hc, J = 0.5 * hc, None  # closer than the secant sees: difference over a shorter step
        elif not fresh:
            J = None  # a stale Jacobian may be the reason: renew it before damping more
        else:
            lam = float(lams[-1] * 10.0)
            if lam > 1e6:
                break
    return T, n
