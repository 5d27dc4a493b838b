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

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from ..anatomy import PATELLA_RATIO, flex, flexion_moves  # noqa: F401  (re-exported: the posture change the studies use)
from ..drr import render_drr
from ..geometry import Pose, Projector
from ..io.ct import CT, MU_WATER, hu_to_mu
from ..volume import Volume

__all__ = ["FlexedKnee", "FlexingSequence", "bone_volumes", "flex", "flexing_sequence", "flexion_moves", "render_posture", "PATELLA_RATIO"]  # flex, flexion_moves: kneereg.anatomy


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


@dataclass
class FlexingSequence:
    """A simulated kinematics sequence of one CT (:func:`flexing_sequence`)."""

    side: str  # the knee's side ("left" / "right")
    flexion_deg: np.ndarray  # (F,) the knee's flexion away from the CT's posture per frame
    cameras: list[np.ndarray]  # per view: (4, 4) world -> camera
    moves: list[dict[str, np.ndarray]]  # per frame: (4, 4) world -> world move of each bone
    images: list[list[np.ndarray]]  # per frame, per view: the realistic radiograph (H, W)

    def truth(self, frame: int, bone: str, view: int = 0) -> np.ndarray:
        """(4, 4) world -> camera ``view`` of ``bone`` in ``frame`` (the CT's world frame)."""
        return self.cameras[view] @ self.moves[frame][bone]


def flexing_sequence(ct: CT, frames: int = 60, views: int = 2, max_flexion: float = 90.0, orbit_deg: float = 0.0,
                     projector: Projector | None = None, values: Mapping[str, int] | None = None, seed: int = 7) -> FlexingSequence:
    """A knee flexing 0 -> ``max_flexion`` deg in ``frames`` frames (tibia and fibula about
    the femur's flexion axis, the patella by :data:`PATELLA_RATIO`; the soft tissue with the
    femur), the whole leg turned 0 -> ``orbit_deg`` about the femur's long axis, seen in one
    or two views (the second turned 90 deg about the CT's long axis through the femur; a training-range
    pose of ``seed``) through the realistic detector (:func:`kneereg.capture.degrade`, a
    seed per frame and view) -- the sequence the tracking benchmark registers."""
    from ..anatomy import anatomical_frames, knee_side
    from ..capture import degrade
    from ..data.bone import BONES
    from ..geometry import rotation_matrix, sample_training_pose

    if views not in (1, 2):
        raise ValueError(f"views: expected 1 or 2, got {views!r}")
    if frames < 1:
        raise ValueError(f"frames: expected at least 1, got {frames!r}")
    table = dict(BONES if values is None else values)
    proj = projector or Projector()
    side = knee_side(ct.labels, ct.affine, table)
    femur = anatomical_frames(ct.labels, ct.affine, table, side)["femur"]
    T = sample_training_pose(np.random.default_rng(seed), sod=700.0)
    shift = np.eye(4)
    shift[:3, 3] = -femur[:3, 3]
    cams = [T.matrix @ shift, Pose(T.R @ rotation_matrix([0.0, 0.0, np.pi / 2]), T.t).matrix @ shift][:views]
    vols = bone_volumes(ct, table)
    degs = np.linspace(0.0, max_flexion, frames)
    orbit = np.linspace(0.0, orbit_deg, frames)
    long_axis = femur @ np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]])  # turns about the femur frame's z
    moves, images = [], []
    for i, d in enumerate(degs):
        turn = flex(long_axis, orbit[i])
        m = {"femur": turn, "tibia": turn @ flex(femur, d), "fibula": turn @ flex(femur, d), "patella": turn @ flex(femur, PATELLA_RATIO * d)}
        moves.append(m)
        images.append([degrade(render_posture(ct, vols, {b: c @ mv for b, mv in m.items()}, proj), np.random.default_rng([i, j])) for j, c in enumerate(cams)])
    return FlexingSequence(side, degs, cams, moves, images)
