"""Training radiographs of a knee flexed away from its CT's posture (``DataConfig.articulate_deg``).

The training CTs are knees at 0-30 deg of flexion, and the radiographs a user registers
are often flexed far more (kinematics: 0-90 deg), where the other bones overlap the
model's bone in ways no training image showed (the correspondences of a femur in a
strongly flexed knee collapse in one view). So a training group's whole-CT DRRs can be
re-posed: the model's bone and the soft tissue stay, every other bone moves rigidly by
the knee-flexion model of :func:`kneereg.anatomy.flexion_moves` (the tibia and fibula
about the femur's flexion axis, the patella by two thirds of the angle), as the studies'
flexed radiographs are made (:mod:`kneereg.phantom.articulate`): a moved bone leaves
water where it was and adds its contrast over water where it goes. From the labelled
traversal the DRR already has, that is two small renders per moved group and pose:
``image - C(T) + C(T M)``, ``C`` the group's contrast ``max(mu - mu_water, 0)``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..anatomy import femur_frame_of, flexion_moves
from ..drr import render_drr
from ..geometry import Projector
from ..io.ct import MU_WATER
from ..volume import Volume
from .bone import BONES
from .patients import Patient

__all__ = ["Posture"]


class Posture:
    """The re-posed DRRs of one patient (its femur frame and the contrast of each group
    of bones that moves together, built on first use and kept)."""

    def __init__(self, patient: Patient, values: Mapping[str, int] | None = None) -> None:
        b = patient.bone
        if b.full is None or b.full_label_map is None:
            raise ValueError(f"patient {patient.patient}: re-posing needs the whole CT (render='full')")
        if b.name not in BONES:
            raise ValueError(f"re-posing holds one bone of {sorted(BONES)} still, got the model's bone {b.name!r}")
        self.patient = patient
        self.values = dict(BONES if values is None else values)
        self.frame = femur_frame_of(b.full_label_map, b.full.spacing, b.full.origin, self.values)  # prepared frame
        self._contrast: dict[str, Volume | None] = {}

    def groups(self, deg: float) -> list[tuple[Volume, np.ndarray]]:
        """``(contrast volume, (4, 4) prepared-frame move)`` of each group of other bones
        that moves when the knee flexes ``deg`` away from the CT's posture, the model's
        bone held; [] where the CT holds no femur to flex about."""
        if self.frame is None:
            return []
        held = self.patient.bone.name
        moves = flexion_moves(self.frame, float(deg), held=held)
        by_move: dict[bytes, list[str]] = {}
        for name, m in moves.items():
            if name != held and not np.allclose(m, np.eye(4)):
                by_move.setdefault(np.round(m, 9).tobytes(), []).append(name)
        out = []
        for names in by_move.values():
            vol = self._group(names)
            if vol is not None:
                out.append((vol, moves[names[0]]))
        return out

    def _group(self, names: list[str]) -> Volume | None:
        """The bones ``names``' contrast over water, cropped to their voxels (None: absent)."""
        key = "+".join(sorted(names))
        if key not in self._contrast:
            b = self.patient.bone
            lab = np.asarray(b.full_label_map)
            m = np.isin(lab, [self.values[n] for n in names if n in self.values]) & ~np.isin(lab, b.labels)
            if not m.any():
                self._contrast[key] = None
            else:
                idx = np.argwhere(m)
                lo, hi = idx.min(0), idx.max(0) + 1
                sl = tuple(slice(int(a), int(c)) for a, c in zip(lo, hi))
                mu = np.asarray(b.full.data)[sl]
                d = np.where(m[sl], np.maximum(mu - np.float32(MU_WATER), 0), 0).astype(np.float32)
                self._contrast[key] = Volume(np.pad(d, 1), tuple(b.full.spacing), b.full.origin + (lo - 1) * b.full.spacing)
        return self._contrast[key]

    def repose(self, drrs: np.ndarray, poses: np.ndarray, projector: Projector, deg: float) -> np.ndarray:
        """``(V, H, W)`` whole-CT line integrals ``drrs`` under ``(V, 4, 4)`` ``poses``
        (prepared frame -> camera) with the knee flexed ``deg`` further."""
        out = np.array(drrs, dtype=np.float32, copy=True)
        for vol, move in self.groups(deg):
            out -= render_drr(vol, poses, projector)
            out += render_drr(vol, poses @ move, projector)
        return np.maximum(out, 0.0)
