"""Radiographs of a CT's knee in another posture: each bone moved rigidly on its own.

The CT is split into its soft tissue (every bone voxel set to water; it moves with the
femur) and each bone's contrast over water (``max(mu - mu_water, 0)`` on its voxels);
a radiograph is the sum of their line integrals, each at its own pose. ``flex`` (:func:`kneereg.anatomy.flex`) turns the
tibia and fibula about the femur's flexion axis (the anatomical frame's x through its
origin, :mod:`kneereg.anatomy`) and the patella by ``PATELLA_RATIO`` of that angle -- the
patella tracks the trochlea at about two thirds of the tibia's angle. The soft tissue
does not deform, which a real knee's would: at large angles the shaft of the tibia leaves
the CT's tissue (moving the shank's tissue with the tibia instead was tried: the two
pieces overlap at the joint as a bright band no radiograph shows). A simplification the
evaluation states.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..anatomy import PATELLA_RATIO, flex, flexion_moves  # noqa: F401  (re-exported: the posture change the studies use)
from ..drr import render_drr
from ..geometry import Pose, Projector
from ..io.ct import CT, MU_WATER, hu_to_mu
from ..volume import Volume

__all__ = ["FlexedKnee", "bone_volumes", "flex", "flexion_moves", "render_posture", "PATELLA_RATIO"]  # flex, flexion_moves: kneereg.anatomy


def bone_volumes(ct: CT, values: Mapping[str, int]) -> dict[str, Volume]:
    """``{"tissue": soft tissue, bone: contrast}`` in the CT frame (``ct.bone_to_world``)."""
    if ct.labels is None:
        raise ValueError(f"{ct.source}: needs the label map")
    mu = hu_to_mu(ct.hu)
    out = {"tissue": Volume(np.where(ct.labels > 0, np.float32(MU_WATER), mu), ct.spacing, ct.origin)}
    for name, v in values.items():
        m = ct.labels == v
        if m.any():
            out[name] = Volume(np.where(m, np.maximum(mu - np.float32(MU_WATER), 0), np.float32(0)), ct.spacing, ct.origin)
    return out


def render_posture(ct: CT, volumes: Mapping[str, Volume], world_to_camera: Mapping[str, np.ndarray], projector: Projector) -> np.ndarray:
    """Line integrals of the tissue and every bone, each at its ``world_to_camera`` pose
    (the tissue takes the femur's)."""
    img = np.zeros(projector.shape, np.float64)
    for name, vol in volumes.items():
        pose = world_to_camera["femur" if name == "tissue" else name]
        img += render_drr(vol, Pose.from_matrix(pose @ ct.bone_to_world), projector)
    return img


class FlexedKnee:
    """Radiographs (line integrals) of a CT's knee flexed away from its posture, with
    one bone (``bone``) held where a pose of its prepared frame puts it -- the truth of
    a registration of that bone is then the pose itself."""

    def __init__(self, ct: CT, bone: str, prepared_to_world: np.ndarray, values: Mapping[str, int] | None = None) -> None:
        from ..anatomy import anatomical_frames, knee_side
        from ..data.bone import BONES

        values = dict(BONES if values is None else values)
        self.ct, self.bone = ct, bone
        self.volumes = bone_volumes(ct, values)
        self.femur_frame = anatomical_frames(ct.labels, ct.affine, values, knee_side(ct.labels, ct.affine, values))["femur"]
        self.world_to_prepared = np.linalg.inv(np.asarray(prepared_to_world, dtype=np.float64))

    def lines(self, pose: Pose, flexion_deg: float, projector: Projector) -> np.ndarray:
        """``(H, W)`` line integrals: ``bone`` at ``pose`` (prepared frame -> camera),
        the rest of the knee flexed by ``flexion_deg`` about it."""
        cam = pose.matrix @ self.world_to_prepared
        moves = flexion_moves(self.femur_frame, flexion_deg, held=self.bone)
        return render_posture(self.ct, self.volumes, {b: cam @ m for b, m in moves.items()}, projector)
