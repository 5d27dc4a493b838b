"""DRR rendering through the compiled core (Siddon exact path, trilinear ray-march, its
slice-aligned form, and that form on the volume's slab stack).

A pixel ``img[v, u]`` is the line integral of attenuation along the ray from the source
to pixel centre ``(u, v)`` inside the volume box. Rendering releases the GIL and runs
in parallel over 4x64 pixel tiles (``RAYON_NUM_THREADS`` sets the thread count); on
x86-64 CPUs with AVX2 every method traces neighbouring rays in SIMD packets (scalar loops
elsewhere; they agree to ~1e-7 for Siddon, ~1e-5 for trilinear and slices). A NaN
or inf voxel that a ray reaches raises ``ValueError`` (``Volume`` rejects them up
front; the core does not rescan the whole grid per render).
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np

from . import _core
from .geometry import Pose, Projector, as_pose_array
from .volume import Volume

__all__ = ["DRR_METHODS", "DrrMethod", "render_drr", "render_drr_jacobian", "render_drr_labels", "view_directions"]

DrrMethod = Literal["siddon", "trilinear", "slices", "slabs"]
DRR_METHODS: tuple[str, ...] = ("siddon", "trilinear", "slices", "slabs")


def _check(volume: Volume, projector: Projector) -> None:
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    if not isinstance(projector, Projector):
        raise ValueError(f"projector: expected a kneereg.Projector, got {type(projector).__name__}")


def _pixel_mask(mask: np.ndarray | None, projector: Projector) -> np.ndarray | None:
    """``mask`` as the C-contiguous ``(H, W)`` bool array the core reads, checked."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.dtype != np.bool_:
        raise ValueError(f"mask: expected a bool array, got dtype {m.dtype}")
    if m.shape != tuple(projector.shape):
        raise ValueError(f"mask: expected the detector's shape {tuple(projector.shape)}, got {m.shape}")
    return np.ascontiguousarray(m)


def render_drr(
    volume: Volume,
    pose: Pose | np.ndarray | Sequence[Pose],
    projector: Projector,
    method: DrrMethod = "siddon",
    step: float | None = None,
    mask: np.ndarray | None = None,
    slab_rays: np.ndarray | None = None,
) -> np.ndarray:
    """Render DRRs of ``volume`` seen under ``pose`` by ``projector``.

    Args:
        volume: the attenuation grid (1/mm) in the bone frame.
        pose: bone -> camera; a :class:`Pose`, a ``(4, 4)`` array, a ``(B, 4, 4)``
            array or a list of poses.
        projector: detector geometry.
        method: ``"siddon"`` (exact path lengths), ``"trilinear"`` (midpoint samples of
            the trilinear interpolant every ``step`` mm; default half the finest spacing)
            or ``"slices"`` (the same interpolant sampled where each ray crosses every
            k-th voxel-centre plane of its dominant axis, k = ``step`` / that axis's
            spacing rounded, default 1: bilinear there, half the gathers) or ``"slabs"``
            (that march on :meth:`Volume.slab_stack`, pre-averaged over the k planes
            each sample stands for along the mean slope of the view's rays that sample
            it: exact for rays of that slope, so far larger steps keep the accuracy;
            default step :meth:`Volume.slab_step`; a stack is built on first use per
            step and view direction and kept on the volume).
        mask: ``(H, W)`` bool, the pixels to render; the others are 0 and cost no ray
            (a caller that reads a region of interest). Each pixel's value is the
            full render's, bit for bit.
        slab_rays: ``"slabs"`` only: the bone-frame ray directions
            (:func:`view_directions`) whose shear every pose's stack takes, instead of
            each pose's own: a caller rendering many nearby poses of one view (a
            refinement) keeps one stack for them.

    Returns:
        ``(H, W)`` float32 for one pose, ``(B, H, W)`` for a batch.

    Example:
        >>> vol = Volume(np.full((32, 32, 32), 0.02, np.float32), spacing=2.0)
        >>> img = render_drr(vol, Pose.canonical_view(0.0), Projector(shape=(64, 64)))
        >>> img.shape
        (64, 64)
    """
    _check(volume, projector)
    poses, batched = as_pose_array(pose)
    mask = _pixel_mask(mask, projector)
    if slab_rays is not None and method != "slabs":
        raise ValueError(f"slab_rays: only for method='slabs', got method={method!r}")
    if method != "slabs":
        out = _core.render_drr(*volume.core_args(), poses, *projector.core_args(), method=method, step=step, mask=mask)
        return out if batched else out[0]
    step = volume.slab_step(step)
    # one stack per view's shear (rounded): the poses that share it render together
    groups: dict[tuple, tuple[np.ndarray, list[int]]] = {}
    if slab_rays is not None:
        groups[()] = (slab_rays, list(range(len(poses))))
    else:
        for b, m in enumerate(poses):
            rays = view_directions(m, projector)
            groups.setdefault(volume.slab_shear(rays), (rays, []))[1].append(b)
    out = np.empty((len(poses), *projector.shape), np.float32)
    for rays, index in groups.values():
        stack = volume.slab_stack(step, rays)
        out[index] = _core.render_drr(*volume.core_args(), np.ascontiguousarray(poses[index]), *projector.core_args(), method=method, step=step, slabs=stack, mask=mask)
    return out if batched else out[0]


def view_directions(pose: Pose | np.ndarray, projector: Projector) -> np.ndarray:
    """``(9, 3)`` bone-frame directions of the rays through the detector's centre, edge
    midpoints and corners under ``pose`` (bone -> camera): where a view's rays point,
    for :meth:`Volume.slab_stack`'s shear."""
    m = pose.matrix if isinstance(pose, Pose) else np.asarray(pose, dtype=np.float64)
    h, w = projector.shape
    u, v = np.meshgrid([-0.5, (w - 1) / 2, w - 0.5], [-0.5, (h - 1) / 2, h - 0.5])
    pix = np.stack([u.ravel(), v.ravel(), np.ones(9)], 1)[[4, 0, 1, 2, 3, 5, 6, 7, 8]]  # the centre first
    return np.linalg.solve(projector.K, pix.T).T @ m[:3, :3]


def render_drr_jacobian(
    volume: Volume,
    pose: Pose | np.ndarray | Sequence[Pose],
    projector: Projector,
    centre: Sequence[float] | np.ndarray,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """How each pixel of the slice-march DRR (``method="slices"``, every plane) changes
    under a small rigid motion of ``volume``: points ``y`` (camera frame) moving to
    ``c + exp(w) (y - c) + d``, ``c`` the camera position of ``centre`` (mm, volume
    frame). One pass instead of twelve probe renders; the volume must vanish where the
    rays enter and leave it (a zero border, as a cropped bone has). ``mask``: as
    :func:`render_drr`'s (the derivatives of the other pixels are 0).

    Returns:
        ``(6, H, W)`` float32 for one pose, ``(B, 6, H, W)`` for a batch: the
        derivatives per radian of ``w`` (camera x, y, z), then per mm of ``d``.
    """
    _check(volume, projector)
    c = np.asarray(centre, dtype=np.float64)
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ValueError(f"centre: expected three finite coordinates (mm), got {centre!r}")
    poses, batched = as_pose_array(pose)
    out = _core.render_drr_jacobian(*volume.core_args(), poses, *projector.core_args(), tuple(float(x) for x in c), mask=_pixel_mask(mask, projector))
    return out if batched else out[0]


def render_drr_labels(
    volume: Volume,
    label_map: np.ndarray,
    labels: Sequence[int],
    pose: Pose | np.ndarray | Sequence[Pose],
    projector: Projector,
) -> np.ndarray:
    """One Siddon DRR per label in one traversal.

    Channel ``c`` integrates ``volume`` over the voxels where ``label_map == labels[c]``;
    with a volume of ones it is each label's path length (a soft bone mask).

    Args:
        label_map: ``(I, J, K)`` integer labels (0..255), the volume's shape.
        labels: the label values to render, distinct.

    Returns:
        ``(L, H, W)`` float32 for one pose, ``(B, L, H, W)`` for a batch.
    """
    _check(volume, projector)
    lm = np.asarray(label_map)
    if lm.shape != volume.shape:
        raise ValueError(f"label_map: expected the volume's shape {volume.shape}, got {lm.shape}")
    if not (np.issubdtype(lm.dtype, np.integer) or lm.dtype == bool):
        raise ValueError(f"label_map: expected integer labels, got dtype {lm.dtype}")
    if lm.dtype != np.uint8:
        if lm.size and (lm.min() < 0 or lm.max() > 255):
            raise ValueError(f"label_map: expected values in 0..255, got range [{lm.min()}, {lm.max()}]")
        lm = lm.astype(np.uint8)
    labs = [int(x) for x in labels]
    if not labs or any(not 0 <= x <= 255 for x in labs):
        raise ValueError(f"labels: expected a non-empty list of values in 0..255, got {labels!r}")
    poses, batched = as_pose_array(pose)
    out = _core.render_drr_labels(volume.data, np.ascontiguousarray(lm), labs, tuple(volume.spacing), tuple(volume.origin), poses, *projector.core_args())
    return out if batched else out[0]
