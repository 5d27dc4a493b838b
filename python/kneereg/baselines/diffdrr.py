"""DiffDRR (Gopalakrishnan & Golland, PyPI ``diffdrr``) in kneereg's geometry.

Importing this module needs the optional dependency ``diffdrr`` (``pip install
"kneereg[dev]"``); ``import kneereg`` does not import it.

Convention mapping (DiffDRR 0.6.1, read from ``diffdrr/{drr,detector,pose,renderers}.py``;
pinned by ``tests/test_diffdrr.py``):

* **World frame.** DiffDRR's world is its subject's ``affine`` (voxel index -> mm) with
  voxel centres at integer indices (``voxel_shift=0.5``). :func:`subject_from_volume`
  uses ``volume.voxel_to_bone()`` as that affine and does *not* recentre, so DiffDRR's
  world frame *is* kneereg's bone frame.
* **Detector frame.** With ``reverse_x_axis=True`` (its default) DiffDRR puts the source
  at 0 and the centre of pixel ``(row r, col c)`` at
  ``(delx * ((W-1)/2 - c) + x0, dely * ((H-1)/2 - r) + y0, sdd)``: x grows to the
  *left* of the image and y *up*. kneereg's camera has pixel ``(u=c, v=r)`` at
  ``(du * (c - cu), dv * (r - cv), sdd)``. So ``X_diffdrr = F @ X_kneereg`` with
  ``F = diag(-1, -1, 1)`` (a proper rotation, 180 deg about the optical axis), and
  ``delx, dely = du, dv``, ``x0 = du * (cu - (W-1)/2)``, ``y0 = dv * (cv - (H-1)/2)``
  (mm; DiffDRR's ``x0, y0`` arguments, *not* its ``detector.x0`` property, which is
  their negative).
* **Pose.** DiffDRR's pose matrix places the detector in the world:
  ``X_world = M @ reorient @ X_det`` (``Detector.forward``: ``reorient.compose(pose)``).
  kneereg's pose maps bone -> camera, ``X_cam = R X_bone + t``. Hence
  ``M = T^-1 @ diag(F, 1) @ reorient^-1``, i.e. ``[[R^T F, -R^T t], [0, 1]]`` for
  ``reorient = I`` (the subject built here has ``orientation=None``).
* **Intensity.** DiffDRR's Siddon sums, over the voxels a ray crosses, ``density x
  (alpha_{k+1} - alpha_k) x |target - source|`` = density x chord length in mm, the
  same unit as kneereg's line integral, so no factor is needed -- *provided* the
  density is the attenuation itself. ``diffdrr.data.read`` would instead rescale HU to
  [0, 1] (``transform_hu_to_density``); :func:`subject_from_volume` stores the
  volume's values unchanged.

Example:
    >>> import numpy as np, kneereg
    >>> from kneereg.baselines.diffdrr import to_diffdrr, render
    >>> vol = kneereg.Volume(np.full((16, 16, 16), 0.02, np.float32), 2.0)
    >>> proj = kneereg.Projector(shape=(32, 32), pixel_spacing=(4.0, 4.0))
    >>> drr, pose = to_diffdrr(vol, kneereg.Pose.canonical_view(30.0), proj)
    >>> render(drr, pose).shape
    (1, 32, 32)
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

try:
    import torch
    import torchio
    from diffdrr.drr import DRR
    from diffdrr.pose import RigidTransform
except ImportError as e:  # pragma: no cover - exercised only without the dev extra
    raise ImportError(
        f"kneereg.baselines.diffdrr needs the optional dependency diffdrr ({e.name} is missing); "
        'install it with: pip install "kneereg[dev]"'
    ) from e

from ..geometry import Pose, Projector, as_pose_array
from ..volume import Volume

__all__ = [
    "CAMERA_TO_DIFFDRR",
    "detector_args",
    "pose_from_diffdrr",
    "pose_to_diffdrr",
    "render",
    "subject_from_volume",
    "to_diffdrr",
]

#: ``X_diffdrr_detector = CAMERA_TO_DIFFDRR @ X_kneereg_camera`` (homogeneous, 4x4):
#: 180 deg about the optical axis (DiffDRR's x runs right-to-left, y bottom-to-top).
CAMERA_TO_DIFFDRR = np.diag([-1.0, -1.0, 1.0, 1.0])


def subject_from_volume(volume: Volume) -> torchio.Subject:
    """A DiffDRR-ready :class:`torchio.Subject` holding ``volume`` unchanged.

    The affine is ``volume.voxel_to_bone()`` (DiffDRR world = kneereg bone frame), the
    density is the attenuation itself (1/mm), ``orientation=None`` (identity reorient),
    no mask. The array is shared with ``volume.data`` where torch allows (no copy).
    """
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    affine = volume.voxel_to_bone()
    data = torch.from_numpy(volume.data)[None]  # (1, I, J, K)
    image = torchio.ScalarImage(tensor=data, affine=affine)
    return torchio.Subject(
        volume=image,
        density=image,
        mask=None,
        orientation=None,
        reorient=torch.eye(4, dtype=torch.float32),
        fiducials=None,
    )


def detector_args(projector: Projector) -> dict[str, Any]:
    """DiffDRR ``DRR(...)`` intrinsics equivalent to ``projector`` (see module doc)."""
    if not isinstance(projector, Projector):
        raise ValueError(f"projector: expected a kneereg.Projector, got {type(projector).__name__}")
    h, w = projector.shape
    du, dv = projector.pixel_spacing
    cu, cv = projector.principal_point  # type: ignore[misc]
    return {
        "sdd": projector.sdd,
        "height": h,
        "width": w,
        "delx": du,
        "dely": dv,
        "x0": du * (cu - (w - 1) / 2.0),
        "y0": dv * (cv - (h - 1) / 2.0),
        "reverse_x_axis": True,
    }


def pose_to_diffdrr(
    pose: Pose | np.ndarray | Sequence[Pose],
    reorient: np.ndarray | torch.Tensor | None = None,
    dtype: torch.dtype = torch.float32,
) -> RigidTransform:
    """kneereg bone->camera pose(s) -> DiffDRR's batched pose ``M`` (detector -> world).

    Args:
        pose: a :class:`Pose`, ``(4, 4)``, ``(B, 4, 4)`` or a list of poses.
        reorient: the subject's ``reorient`` (4, 4); identity (the subject of
            :func:`subject_from_volume`) by default. DiffDRR's world must be the bone
            frame (true for :func:`subject_from_volume`).

    Returns:
        A :class:`diffdrr.pose.RigidTransform` of shape ``(B, 4, 4)``.
    """
    T, _ = as_pose_array(pose)  # (B, 4, 4) bone -> camera
    re = np.eye(4) if reorient is None else np.asarray(reorient, dtype=np.float64).reshape(4, 4)
    M = np.linalg.inv(T) @ CAMERA_TO_DIFFDRR.T @ np.linalg.inv(re)  # (B, 4, 4)
    return RigidTransform(torch.as_tensor(M, dtype=dtype))


def pose_from_diffdrr(rt: RigidTransform | torch.Tensor, reorient: np.ndarray | torch.Tensor | None = None) -> list[Pose]:
    """Inverse of :func:`pose_to_diffdrr`: DiffDRR poses -> kneereg bone->camera poses."""
    M = rt.matrix if isinstance(rt, RigidTransform) else rt
    M = np.asarray(M.detach().cpu().numpy() if isinstance(M, torch.Tensor) else M, dtype=np.float64).reshape(-1, 4, 4)
    re = np.eye(4) if reorient is None else np.asarray(reorient, dtype=np.float64).reshape(4, 4)
    T = CAMERA_TO_DIFFDRR.T @ np.linalg.inv(M @ re)  # (B, 4, 4)
    out = []
    for m in T:
        # float32 round trips leave ~1e-7 of non-orthogonality: re-orthonormalise
        u, _, vt = np.linalg.svd(m[:3, :3])
        out.append(Pose(u @ vt, m[:3, 3]))
    return out


def to_diffdrr(
    volume: Volume,
    pose: Pose | np.ndarray | Sequence[Pose],
    projector: Projector,
    renderer: str = "siddon",
    **drr_kwargs: Any,
) -> tuple[DRR, RigidTransform]:
    """A DiffDRR ``DRR`` module and pose that render what ``kneereg.render_drr`` renders.

    Args:
        volume, pose, projector: as for :func:`kneereg.render_drr`.
        renderer: DiffDRR's ``"siddon"`` (default) or ``"trilinear"``.
        drr_kwargs: passed to ``diffdrr.drr.DRR`` (e.g. ``patch_size``); the detector
            arguments come from :func:`detector_args`.

    Returns:
        ``(drr, pose_rt)``: ``drr(pose_rt)`` is a ``(B, 1, H, W)`` tensor whose
        ``[b, 0, v, u]`` equals kneereg's ``img[b, v, u]`` (same unit: attenuation x mm).
    """
    drr = DRR(subject_from_volume(volume), renderer=renderer, **detector_args(projector), **drr_kwargs)
    return drr, pose_to_diffdrr(pose)


def render(drr: DRR, pose_rt: RigidTransform) -> np.ndarray:
    """Run ``drr(pose_rt)`` without autograd; returns ``(B, H, W)`` float32 numpy."""
    with torch.no_grad():
        img = drr(pose_rt)  # (B, 1, H, W)
    return img[:, 0].cpu().numpy().astype(np.float32, copy=False)
