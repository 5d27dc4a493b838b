"""Knee joint angles and translations in the Grood & Suntay (1983) joint coordinate system.

Frames: each bone's anatomical frame is a rigid map bone -> world whose axes are,
for a **right** knee, x = lateral (the patient's right), y = anterior, z = superior
(DESIGN.md; the CT frame of kneereg's phantoms and LLP26 knees is the femur's). A
**left** knee's frames use the same physical directions (x = the patient's right =
medial); its angles are computed on the mirror image (x -> -x), so that every angle
and translation has the same sign meaning on both sides.

Axes (right-knee form): e1 = the femur's x (flexion axis, fixed in the femur), e3 =
the tibia's z (long axis, fixed in the tibia), e2 = e3 x e1 / |e3 x e1| (floating).

* ``flexion_deg``: about e1, positive when the tibia's long axis turns anterior
  of the femur's (the knee bends);
* ``valgus_deg``: 90 deg minus the angle between e1 and e3, positive when the
  distal tibia moves away from the midline (valgus), negative for varus;
* ``external_rotation_deg``: about e3, positive when the tibia's anterior axis turns
  lateral (the foot points outward);
* translations: the tibia's origin relative to the femur's written in the
  (non-orthogonal) basis e1, e2, e3, as Grood & Suntay do -- ``lateral_mm`` along e1,
  ``anterior_mm`` along e2, ``distraction_mm`` along -e3 (the joint opening).

A rotation ``Rx(-flexion) @ Ry(-valgus) @ Rz(-external rotation)`` of the tibia in
the femur's frame (right knee) decomposes exactly into those three angles; the tests
check that and the mirror symmetry.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

__all__ = ["JointAngles", "joint_angles", "MIRROR"]

MIRROR = np.diag([-1.0, 1.0, 1.0, 1.0])  # x -> -x: a left knee seen as a right one


@dataclass(frozen=True)
class JointAngles:
    """The six Grood & Suntay coordinates of the distal bone relative to the proximal."""

    flexion_deg: float
    valgus_deg: float
    external_rotation_deg: float
    lateral_mm: float
    anterior_mm: float
    distraction_mm: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _check_rigid(name: str, m: np.ndarray) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite (4, 4) rigid transform, got shape {a.shape}")
    r = a[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0:
        raise ValueError(f"{name}: the 3x3 block is not a rotation (orthonormal, det +1)")
    return a


def joint_angles(
    proximal_to_world: np.ndarray,
    distal_to_world: np.ndarray,
    side: Literal["left", "right"],
) -> JointAngles:
    """Grood & Suntay coordinates of the distal bone (tibia, or patella) relative to the
    proximal one (femur), from their anatomical frames in any common world frame (e.g.
    the camera's: registered pose @ anatomical frame).

    Args:
        proximal_to_world, distal_to_world: (4, 4) anatomical frame -> world.
        side: 'left' or 'right' knee (module docstring).
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    f = _check_rigid("proximal_to_world", proximal_to_world)
    t = _check_rigid("distal_to_world", distal_to_world)
    rel = np.linalg.inv(f) @ t  # distal frame in the proximal's coordinates
    if side == "left":
        rel = MIRROR @ rel @ MIRROR
    r, p = rel[:3, :3], rel[:3, 3]
    e1 = np.array([1.0, 0.0, 0.0])
    e3 = r[:, 2]
    cross = np.cross(e3, e1)
    n = np.linalg.norm(cross)
    if n < 1e-9:
        raise ValueError("the tibia's long axis is parallel to the femur's flexion axis: the joint coordinate system is undefined")
    e2 = cross / n
    flexion = np.degrees(np.arctan2(-e2[2], e2[1]))
    valgus = np.degrees(np.arccos(np.clip(e1 @ e3, -1.0, 1.0))) - 90.0
    y_t = r[:, 1]
    external = np.degrees(np.arctan2(y_t @ np.cross(e2, e3), y_t @ e2))
    q = np.linalg.solve(np.stack([e1, e2, e3], axis=1), p)  # p = q1 e1 + q2 e2 + q3 e3
    return JointAngles(
        flexion_deg=float(flexion),
        valgus_deg=float(valgus),
        external_rotation_deg=float(external),
        lateral_mm=float(q[0]),
        anterior_mm=float(q[1]),
        distraction_mm=float(-q[2]),
    )
