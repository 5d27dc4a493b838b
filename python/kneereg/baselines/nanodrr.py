"""nanodrr (PyPI ``nanodrr``, a performance-oriented reimplementation of DiffDRR) in
kneereg's geometry.

Importing this module needs the optional dependency ``nanodrr`` (``pip install
"kneereg[dev]"``); ``import kneereg`` does not import it.

Convention mapping (nanodrr 0.1.7, read from ``nanodrr/{drr,camera,data,geometry}``;
pinned by ``tests/test_nanodrr.py``):

* **World frame.** nanodrr's world is its subject's affine (voxel index -> mm, voxel
  centres at integer indices). :func:`subject_from_volume` uses
  ``volume.voxel_to_bone()``, so nanodrr's world *is* kneereg's bone frame. Its
  ``(1, 1, D, H, W)`` image is kneereg's ``(I, J, K)`` array transposed to ``(K, J, I)``
  (``Subject._to_bcdhw``), so grid ``x, y, z`` are array axes ``i, j, k``.
* **Camera frame.** nanodrr casts from a source at 0 to pixel ``(row v, col u)`` at
  ``sdd K^-1 (u + 0.5, v + 0.5, 1)`` with ``cx = x0/delx + W/2``: x along columns, y
  down rows, +z to the detector -- kneereg's camera frame, no flip. Matching pixel
  centres needs ``delx, dely = du, dv``, ``x0 = du (cu - (W-1)/2)``,
  ``y0 = dv (cv - (H-1)/2)``.
* **Pose.** nanodrr's ``rt_inv`` maps camera -> world; kneereg's pose maps bone ->
  camera (``Xc = R X + t``), so ``rt_inv = T^-1 = [[R^T, -R^T t], [0, 1]]``.
* **Intensity.** ``convert_to_mu=False`` keeps the attenuation unchanged (nanodrr's
  default would map HU -> mu). Each ray is clipped to the trilinear support and
  sampled at the midpoints of ``n_samples`` equal parts, each weighted by its length in
  mm: attenuation x mm, kneereg's unit. Edge difference: nanodrr's interpolant is zero
  padded (it ramps to 0 over ``[-1, 0]`` and ``[n-1, n]`` in index units), kneereg's is
  edge-clamped up to the box face ``-0.5`` / ``n - 0.5``; the two coincide when the
  outermost voxel layer is zero.

Example:
    >>> import numpy as np, kneereg
    >>> from kneereg.baselines.nanodrr import to_nanodrr, render
    >>> vol = kneereg.Volume(np.full((16, 16, 16), 0.02, np.float32), 2.0)
    >>> proj = kneereg.Projector(shape=(32, 32), pixel_spacing=(4.0, 4.0))
    >>> subject, drr, rt_inv = to_nanodrr(vol, kneereg.Pose.canonical_view(30.0), proj)
    >>> render(subject, drr, rt_inv, n_samples=64).shape
    (1, 32, 32)
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

try:
    import torch
    import torchio
    from nanodrr.data import Subject
    from nanodrr.drr import DRR
except ImportError as e:  # pragma: no cover - exercised only without the dev extra
    raise ImportError(
        f"kneereg.baselines.nanodrr needs the optional dependency nanodrr ({e.name} is missing); "
        'install it with: pip install "kneereg[dev]"'
    ) from e

from ..geometry import Pose, Projector, as_pose_array
from ..volume import Volume

__all__ = [
    "camera_args",
    "drr_from_projector",
    "pose_from_nanodrr",
    "pose_jacobian",
    "pose_to_nanodrr",
    "render",
    "subject_from_volume",
    "to_nanodrr",
]


def subject_from_volume(volume: Volume) -> Subject:
    """A nanodrr :class:`~nanodrr.data.Subject` holding ``volume``'s attenuation unchanged.

    The affine is ``volume.voxel_to_bone()`` (nanodrr world = kneereg bone frame),
    ``convert_to_mu=False`` (no HU -> mu mapping), no labelmap (one class). The data is
    copied once, into nanodrr's ``(1, 1, K, J, I)`` layout.
    """
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    image = torchio.ScalarImage(tensor=torch.from_numpy(volume.data)[None], affine=volume.voxel_to_bone())
    return Subject.from_images(image, convert_to_mu=False)


def camera_args(projector: Projector) -> dict[str, Any]:
    """``DRR.from_carm_intrinsics`` arguments equivalent to ``projector`` (see module doc)."""
    if not isinstance(projector, Projector):
        raise ValueError(f"projector: expected a kneereg.Projector, got {type(projector).__name__}")
    h, w = projector.shape
    du, dv = projector.pixel_spacing
    cu, cv = projector.principal_point  # type: ignore[misc]
    return {
        "sdd": float(projector.sdd),
        "delx": float(du),
        "dely": float(dv),
        "x0": float(du * (cu - (w - 1) / 2.0)),
        "y0": float(dv * (cv - (h - 1) / 2.0)),
        "height": int(h),
        "width": int(w),
    }


def drr_from_projector(projector: Projector, dtype: torch.dtype = torch.float32) -> DRR:
    """A nanodrr :class:`~nanodrr.drr.DRR` (cone beam) with ``projector``'s intrinsics."""
    return DRR.from_carm_intrinsics(**camera_args(projector), dtype=dtype)


def pose_to_nanodrr(pose: Pose | np.ndarray | Sequence[Pose], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """kneereg bone->camera pose(s) -> nanodrr's ``rt_inv`` (camera -> world), ``(B, 4, 4)``."""
    T, _ = as_pose_array(pose)  # (B, 4, 4) bone -> camera
    return torch.as_tensor(np.linalg.inv(T), dtype=dtype)


def pose_from_nanodrr(rt_inv: torch.Tensor | np.ndarray) -> list[Pose]:
    """Inverse of :func:`pose_to_nanodrr`: ``rt_inv`` ``(B, 4, 4)`` -> kneereg poses."""
    m = rt_inv.detach().cpu().numpy() if isinstance(rt_inv, torch.Tensor) else rt_inv
    T = np.linalg.inv(np.asarray(m, dtype=np.float64).reshape(-1, 4, 4))
    out = []
    for t in T:
        u, _, vt = np.linalg.svd(t[:3, :3])  # float32 round trips: re-orthonormalise
        out.append(Pose(u @ vt, t[:3, 3]))
    return out


def to_nanodrr(
    volume: Volume, pose: Pose | np.ndarray | Sequence[Pose], projector: Projector
) -> tuple[Subject, DRR, torch.Tensor]:
    """``(subject, drr, rt_inv)`` such that :func:`render` gives what
    ``kneereg.render_drr(volume, pose, projector, method="trilinear")`` approximates:
    ``[b, v, u]`` of both is the same pixel's line integral (attenuation x mm)."""
    return subject_from_volume(volume), drr_from_projector(projector), pose_to_nanodrr(pose)


def render(subject: Subject, drr: DRR, rt_inv: torch.Tensor, n_samples: int = 500, backend: str = "auto") -> np.ndarray:
    """Run ``drr(subject, rt_inv, n_samples)`` without autograd; ``(B, H, W)`` float32 numpy.

    ``n_samples`` midpoint samples per ray inside the volume; ``backend="auto"`` is
    nanodrr's ``grid_sample`` path on CPU.
    """
    with torch.no_grad():
        img = drr(subject, rt_inv, n_samples=n_samples, backend=backend)  # (B, 1, H, W)
    return img[:, 0].cpu().numpy().astype(np.float32, copy=False)


def _hat(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=w.dtype)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])


def pose_jacobian(subject: Subject, drr: DRR, pose: Pose | np.ndarray, centre: Sequence[float], n_samples: int = 256) -> np.ndarray:
    """nanodrr's DRR differentiated by torch's forward-mode autograd (``torch.func.jacfwd``)
    with respect to the motion :func:`kneereg.drr.render_drr_jacobian` uses -- camera
    points ``y -> c + exp(w) (y - c) + d``, ``c`` the camera position of ``centre``
    (bone frame, mm) -- at ``pose`` (bone -> camera): ``(6, H, W)`` float32 numpy, per
    radian of ``w`` then per mm of ``d``."""
    T = torch.as_tensor(as_pose_array(pose)[0][0], dtype=torch.float32)
    c = torch.as_tensor(np.asarray(centre, dtype=np.float64), dtype=torch.float32)
    R, t = T[:3, :3], T[:3, 3]
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]])

    def image(delta: torch.Tensor) -> torch.Tensor:
        R2 = torch.linalg.matrix_exp(_hat(delta[:3])) @ R
        t2 = R @ c + t + delta[3:] - R2 @ c
        moved = torch.cat([torch.cat([R2, t2[:, None]], 1), bottom], 0)
        return drr(subject, torch.linalg.inv(moved)[None], n_samples=n_samples)[0, 0]

    jac = torch.func.jacfwd(image)(torch.zeros(6))  # (H, W, 6)
    return jac.permute(2, 0, 1).detach().numpy().astype(np.float32)
