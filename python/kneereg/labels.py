"""Density-weighted point sampling and projection labels (DESIGN.md "Correspondence").

Under a pose, point ``i`` lands in pixel ``p_i = round(v_i) * W + round(u_i)``; a pixel's
positive set is every point landing in it (the transmission geometry of the paper,
section 3.3), returned for all pixels at once in CSR form.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from . import _core
from .geometry import Pose, Projector, as_pose_array
from .volume import Volume

__all__ = ["sample_points", "project_points", "positive_sets"]


def _points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {p.shape}")
    p = np.ascontiguousarray(p, dtype=np.float32)
    if not np.isfinite(p).all():
        raise ValueError("points: contains NaN or inf")
    return p


def sample_points(
    volume: Volume,
    n: int,
    seed: int = 0,
    label_map: np.ndarray | None = None,
    label: int | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Draw ``n`` bone-frame points with probability proportional to attenuation.

    Each point is jittered uniformly inside its voxel; the same seed gives the same
    points. With ``label_map`` (``(I, J, K)`` integers) and ``label``, only voxels of
    that label are eligible.

    Returns:
        ``(n, 3)`` float32 points (mm); with a ``label_map``, also ``(n,)`` uint8 labels.
    """
    if not isinstance(volume, Volume):
        raise ValueError(f"volume: expected a kneereg.Volume, got {type(volume).__name__}")
    if isinstance(n, bool) or int(n) != n or n <= 0:
        raise ValueError(f"n: expected a positive integer, got {n!r}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    lm = None
    if label_map is not None:
        lm = np.asarray(label_map)
        if lm.shape != volume.shape:
            raise ValueError(f"label_map: expected the volume's shape {volume.shape}, got {lm.shape}")
        lm = np.ascontiguousarray(lm, dtype=np.uint8)
    elif label is not None:
        raise ValueError("label: given without a label_map to select it from")
    pts, labs = _core.sample_points(*volume.core_args(), int(n), int(seed), lm, None if label is None else int(label))
    return (pts, labs) if lm is not None else pts


def project_points(points: np.ndarray, pose: Pose | np.ndarray, projector: Projector) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project bone-frame points.

    Returns:
        ``uv`` ``(N, 2)`` float64 pixel coordinates, ``depth`` ``(N,)`` camera z (mm),
        ``pixel`` ``(N,)`` int64 flat index ``round(v) * W + round(u)``, -1 outside.
    """
    poses, batched = as_pose_array(pose)
    if batched:
        raise ValueError("pose: expected a single pose")
    return _core.project_points(_points(points), poses[0], *projector.core_args())


def positive_sets(points: np.ndarray, pose: Pose | np.ndarray | Sequence[Pose], projector: Projector) -> tuple[np.ndarray, np.ndarray]:
    """Every pixel's positive set as CSR ``(indptr, indices)``.

    For one pose ``indptr`` has ``H * W + 1`` entries and ``indices[indptr[p]:indptr[p+1]]``
    are the points landing in pixel ``p``; for ``B`` poses the CSR has ``B * H * W`` rows,
    row ``b * H * W + p``.
    """
    poses, _ = as_pose_array(pose)
    return _core.positive_sets(_points(points), poses, *projector.core_args())
