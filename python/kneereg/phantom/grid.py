"""Voxel grid, sub-boxes and rigid transforms used to assemble the phantoms.

Each bone is evaluated only on the sub-box of the grid that its bounding box covers
(a few hundred thousand voxels instead of the whole volume), in the bone's own
local frame (the tibia and fibula are rotated by flexion and varus/valgus).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Box = tuple[slice, slice, slice]


@dataclass(frozen=True)
class Rigid:
    """``p_world = rotation @ p_local + translation`` (mm)."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    @staticmethod
    def identity() -> "Rigid":
        return Rigid(np.eye(3), np.zeros(3))

    @staticmethod
    def about(rotation: np.ndarray, pivot: np.ndarray) -> "Rigid":
        """Rotation about a fixed point ``pivot``."""
        pivot = np.asarray(pivot, dtype=np.float64)
        return Rigid(np.asarray(rotation, dtype=np.float64), pivot - rotation @ pivot)

    def compose(self, other: "Rigid") -> "Rigid":
        """``self o other``: apply ``other`` first."""
        return Rigid(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) local -> world."""
        return np.asarray(points) @ self.rotation.T + self.translation

    def inverse_apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) or (3,) world -> local."""
        return (np.asarray(points) - self.translation) @ self.rotation

    def world_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned world bounding box of the local box [lo, hi]."""
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        w = self.apply(corners)
        return w.min(axis=0), w.max(axis=0)


@dataclass(frozen=True)
class Grid:
    """Voxel centres ``origin + index * spacing`` (mm) of an (I, J, K) volume."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: np.ndarray  # (3,) position of voxel (0, 0, 0) centre

    def box(self, lo: np.ndarray, hi: np.ndarray) -> Box | None:
        """Index slices of the voxels whose centres lie in [lo, hi] (None if empty)."""
        sl = []
        for a in range(3):
            i0 = int(np.ceil((lo[a] - self.origin[a]) / self.spacing[a]))
            i1 = int(np.floor((hi[a] - self.origin[a]) / self.spacing[a])) + 1
            i0, i1 = max(i0, 0), min(i1, self.shape[a])
            if i1 <= i0:
                return None
            sl.append(slice(i0, i1))
        return (sl[0], sl[1], sl[2])

    def axes(self, box: Box) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Broadcastable voxel-centre coordinates of a box: (n0,1,1), (1,n1,1), (1,1,n2), float32."""
        out = []
        for a, s in enumerate(box):
            c = (self.origin[a] + np.arange(s.start, s.stop) * self.spacing[a]).astype(np.float32)
            shape = [1, 1, 1]
            shape[a] = c.size
            out.append(c.reshape(shape))
        return out[0], out[1], out[2]

    def local_coords(self, box: Box, pose: Rigid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Coordinates of a box's voxel centres in a local frame (``pose``: local -> world).

        Returns broadcastable axes for the identity pose (cheap) and full (n0,n1,n2)
        float32 arrays otherwise.
        """
        x, y, z = self.axes(box)
        if np.allclose(pose.rotation, np.eye(3)) and np.allclose(pose.translation, 0.0):
            return x, y, z
        r = pose.rotation.astype(np.float32)
        t = pose.translation.astype(np.float32)
        dx, dy, dz = x - t[0], y - t[1], z - t[2]
        # local = R^T (world - t): row i of R^T is column i of R.
        lx = dx * r[0, 0] + dy * r[1, 0] + dz * r[2, 0]
        ly = dx * r[0, 1] + dy * r[1, 1] + dz * r[2, 1]
        lz = dx * r[0, 2] + dy * r[1, 2] + dz * r[2, 2]
        return lx, ly, lz
