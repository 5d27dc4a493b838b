"""Projection geometry, mirroring ``rust/src/geometry.rs`` (DESIGN.md "Geometry").

* Bone frame (mm): voxel ``(i, j, k)`` of a volume has centre ``origin + (i, j, k) * spacing``.
  Phantom axes: 0 medial-lateral, 1 posterior->anterior, 2 inferior->superior.
* Camera frame (mm): source at the origin, +z towards the detector (plane ``z = sdd``),
  +x along detector columns (u), +y down rows (v); pixel centres at integer ``(u, v)``;
  images are ``img[v, u]``.
* ``K = [[sdd/du, 0, cu], [0, sdd/dv, cv], [0, 0, 1]]``: the projector is a pinhole camera.
* A :class:`Pose` maps bone to camera, ``Xc = R @ Xb + t``; ``t[2]`` is the
  source-to-object distance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .defaults import DEFAULT_PIXEL_SPACING, DEFAULT_SDD, DEFAULT_SHAPE, DEFAULT_SOD

__all__ = [
    "Projector",
    "Pose",
    "rotation_matrix",
    "canonical_view",
    "sample_training_pose",
    "DEFAULT_SDD",
    "DEFAULT_PIXEL_SPACING",
    "DEFAULT_SHAPE",
    "DEFAULT_SOD",
]


def _finite(name: str, x: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: expected finite values, got {x!r}")
    return x


@dataclass(frozen=True)
class Projector:
    """Cone-beam intrinsics of a flat detector.

    Args:
        sdd: source-to-detector distance, mm (> 0).
        pixel_spacing: ``(du, dv)`` mm along columns and rows (> 0).
        shape: detector ``(H, W)`` in pixels.
        principal_point: ``(cu, cv)`` pixels; default the detector centre
            ``((W-1)/2, (H-1)/2)``.

    Example:
        >>> p = Projector()
        >>> p.K[0, 0]
        625.0
    """

    sdd: float = DEFAULT_SDD
    pixel_spacing: tuple[float, float] = DEFAULT_PIXEL_SPACING
    shape: tuple[int, int] = DEFAULT_SHAPE
    principal_point: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        sdd = float(self.sdd)
        if not (np.isfinite(sdd) and sdd > 0):
            raise ValueError(f"sdd: expected a finite value > 0 mm, got {self.sdd!r}")
        ps = tuple(float(x) for x in np.atleast_1d(np.asarray(self.pixel_spacing, dtype=float)))
        if len(ps) == 1:
            ps = (ps[0], ps[0])
        if len(ps) != 2 or not all(np.isfinite(x) and x > 0 for x in ps):
            raise ValueError(f"pixel_spacing: expected (du, dv) > 0 mm, got {self.pixel_spacing!r}")
        shape = tuple(int(x) for x in self.shape)
        if len(shape) != 2 or min(shape) <= 0 or any(int(a) != a for a in self.shape):
            raise ValueError(f"shape: expected (H, W) positive integers, got {self.shape!r}")
        pp = self.principal_point
        if pp is None:
            pp = ((shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0)
        pp = (float(pp[0]), float(pp[1]))
        if not all(np.isfinite(pp)):
            raise ValueError(f"principal_point: expected finite (cu, cv), got {self.principal_point!r}")
        object.__setattr__(self, "sdd", sdd)
        object.__setattr__(self, "pixel_spacing", ps)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "principal_point", pp)

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) float64 intrinsic matrix."""
        du, dv = self.pixel_spacing
        cu, cv = self.principal_point  # type: ignore[misc]
        return np.array([[self.sdd / du, 0.0, cu], [0.0, self.sdd / dv, cv], [0.0, 0.0, 1.0]])

    def in_view(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which camera-frame ``(N, 3)`` points lie between the source and
        the detector (``0 < z < sdd``) and project onto it (pixel centres -0.5 .. W - 0.5)."""
        xc = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        z = xc[:, 2]
        front = (z > 1e-6) & (z < self.sdd)
        uv = (xc @ self.K.T)[:, :2] / np.where(front, z, 1.0)[:, None]
        h, w = self.shape
        return front & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)

    def core_args(self) -> tuple[float, tuple[float, float], tuple[int, int], tuple[float, float]]:
        """The plain values the compiled core takes: ``(sdd, spacing, shape, principal)``."""
        return self.sdd, self.pixel_spacing, self.shape, self.principal_point  # type: ignore[return-value]

    def scaled(self, factor: float) -> "Projector":
        """The same detector resampled by ``factor`` (0.5 = half the pixels per side)."""
        h, w = (max(1, round(s * factor)) for s in self.shape)
        sx, sy = self.shape[1] / w, self.shape[0] / h
        cu, cv = self.principal_point  # type: ignore[misc]
        return Projector(
            self.sdd,
            (self.pixel_spacing[0] * sx, self.pixel_spacing[1] * sy),
            (h, w),
            ((cu + 0.5) / sx - 0.5, (cv + 0.5) / sy - 0.5),
        )

    def to_dict(self) -> dict:
        return {
            "sdd": self.sdd,
            "pixel_spacing": list(self.pixel_spacing),
            "shape": list(self.shape),
            "principal_point": list(self.principal_point),  # type: ignore[arg-type]
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Projector":
        return cls(d["sdd"], tuple(d["pixel_spacing"]), tuple(d["shape"]), d.get("principal_point"))


def rotation_matrix(rotvec: Sequence[float] | np.ndarray) -> np.ndarray:
    """Rodrigues: the (3, 3) rotation of ``|w|`` radians about ``w / |w|``."""
    w = _finite("rotvec", np.asarray(rotvec, dtype=np.float64).reshape(3))
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def _axis_rot(axis: int, angle: float) -> np.ndarray:
    w = np.zeros(3)
    w[axis] = angle
    return rotation_matrix(w)


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``Xc = R @ X + t`` (bone -> camera unless stated).

    Example:
        >>> T = Pose.canonical_view(0.0, sod=700.0)
        >>> T.apply(np.zeros((1, 3)))[0, 2]
        700.0
    """

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = np.asarray(self.R, dtype=np.float64)
        t = np.asarray(self.t, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3):
            raise ValueError(f"R: expected shape (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise ValueError(f"t: expected shape (3,), got {t.shape}")
        _finite("R", R)
        _finite("t", t)
        dev = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
        if dev > 1e-6:
            raise ValueError(f"R: expected a rotation (orthonormal, det +1), deviation {dev:.3e}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    @classmethod
    def from_matrix(cls, m: np.ndarray | Sequence[Sequence[float]]) -> "Pose":
        """From a (4, 4) homogeneous matrix whose last row is (0, 0, 0, 1)."""
        m = np.asarray(m, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"pose: expected a (4, 4) matrix, got shape {m.shape}")
        _finite("pose", m)
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-9):
            raise ValueError(f"pose: expected last row (0, 0, 0, 1), got {m[3]}")
        return cls(m[:3, :3], m[:3, 3])

    @property
    def matrix(self) -> np.ndarray:
        """The (4, 4) float64 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    def __matmul__(self, other: "Pose") -> "Pose":
        """Composition: ``(a @ b).apply(x) == a.apply(b.apply(x))``."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def inverse(self) -> "Pose":
        return Pose(self.R.T, -self.R.T @ self.t)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform ``(N, 3)`` points; returns float64 ``(N, 3)``."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {p.shape}")
        return p @ self.R.T + self.t

    @classmethod
    def from_axis_angle(cls, rotvec: Sequence[float] | np.ndarray, t: Sequence[float] | np.ndarray = (0, 0, 0)) -> "Pose":
        """Rotation of ``|rotvec|`` radians about its direction, then translation ``t``."""
        return cls(rotation_matrix(rotvec), np.asarray(t, dtype=np.float64))

    @property
    def rotvec(self) -> np.ndarray:
        """The rotation vector (axis * angle, radians)."""
        R = self.R
        angle = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        if angle < 1e-12:
            return np.zeros(3)
        if np.pi - angle < 1e-6:
            # near pi the antisymmetric part vanishes: read the axis off R + I
            M = (R + np.eye(3)) / 2
            axis = M[:, int(np.argmax(np.diag(M)))]
            return axis / np.linalg.norm(axis) * angle
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        return w / (2 * np.sin(angle)) * angle

    @classmethod
    def from_euler_zxy(cls, angles: Sequence[float], t: Sequence[float] = (0, 0, 0), degrees: bool = False) -> "Pose":
        """``R = Rz(a) @ Rx(b) @ Ry(c)`` for ``angles = (a, b, c)``."""
        a, b, c = np.deg2rad(angles) if degrees else np.asarray(angles, dtype=float)
        return cls(_axis_rot(2, a) @ _axis_rot(0, b) @ _axis_rot(1, c), np.asarray(t, dtype=float))

    def euler_zxy(self, degrees: bool = False) -> np.ndarray:
        """Angles ``(a, b, c)`` with ``R = Rz(a) Rx(b) Ry(c)`` (inverse of from_euler_zxy)."""
        R = self.R
        b = np.arcsin(np.clip(R[2, 1], -1, 1))
        a = np.arctan2(-R[0, 1], R[1, 1])
        c = np.arctan2(-R[2, 0], R[2, 2])
        out = np.array([a, b, c])
        return np.rad2deg(out) if degrees else out

    @classmethod
    def canonical_view(cls, azimuth_deg: float = 0.0, sod: float = DEFAULT_SOD) -> "Pose":
        """The view at ``azimuth_deg`` about the long axis (0 = AP, 90 = lateral).

        AP looks along -axis 1 (source anterior, detector posterior) with superior up;
        the bone-frame origin sits on the optical axis at depth ``sod``.
        """
        ap = np.array([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]])
        return cls(ap @ _axis_rot(2, np.deg2rad(azimuth_deg)), np.array([0.0, 0.0, float(sod)]))

    def rotation_error_deg(self, other: "Pose") -> float:
        """Angle (degrees) of the relative rotation between two poses."""
        c = (np.trace(self.R.T @ other.R) - 1) / 2
        return float(np.rad2deg(np.arccos(np.clip(c, -1, 1))))


def canonical_view(azimuth_deg: float = 0.0, sod: float = DEFAULT_SOD) -> Pose:
    """Alias of :meth:`Pose.canonical_view`."""
    return Pose.canonical_view(azimuth_deg, sod)


def sample_training_pose(
    rng: np.random.Generator,
    sod: float = DEFAULT_SOD,
    azimuth_deg: float = 90.0,
    tilt_deg: float = 15.0,
    shift_mm: float = 20.0,
    depth_jitter_mm: float = 50.0,
) -> Pose:
    """The paper's training-pose sampler (section 4.1), seeded by ``rng``.

    Azimuth uniform in ``+-azimuth_deg`` about the bone's long axis from the AP view
    (through oblique to lateral), an out-of-axis tilt of up to ``tilt_deg`` about a
    random detector-parallel axis, an in-plane shift of ``+-shift_mm`` and a depth of
    ``sod +- depth_jitter_mm``. Rotation is about the bone-frame origin.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    az = rng.uniform(-azimuth_deg, azimuth_deg)
    base = Pose.canonical_view(az, 0.0)
    phi = rng.uniform(0, 2 * np.pi)
    tilt = np.deg2rad(rng.uniform(0, tilt_deg))
    R_tilt = rotation_matrix(np.array([np.cos(phi), np.sin(phi), 0.0]) * tilt)
    t = np.array(
        [
            rng.uniform(-shift_mm, shift_mm),
            rng.uniform(-shift_mm, shift_mm),
            sod + rng.uniform(-depth_jitter_mm, depth_jitter_mm),
        ]
    )
    return Pose(R_tilt @ base.R, t)


PoseLike = "Pose | np.ndarray | Sequence[Pose]"


def as_pose_array(pose: "Pose | np.ndarray | Sequence[Pose]") -> tuple[np.ndarray, bool]:
    """Normalise a pose argument to a C-contiguous ``(B, 4, 4)`` float64 array.

    Returns the array and whether the input was a batch (a ``(B, 4, 4)`` array or a
    sequence of poses) rather than a single pose.
    """
    if isinstance(pose, Pose):
        return pose.matrix[None], False
    if isinstance(pose, (list, tuple)) and pose and all(isinstance(p, Pose) for p in pose):
        return np.ascontiguousarray(np.stack([p.matrix for p in pose])), True
    m = np.asarray(pose, dtype=np.float64)
    if m.shape == (4, 4):
        return np.ascontiguousarray(m[None]), False
    if m.ndim == 3 and m.shape[1:] == (4, 4) and m.shape[0] > 0:
        return np.ascontiguousarray(m), True
    raise ValueError(f"pose: expected a Pose, a (4, 4) or (B, 4, 4) array or a list of Pose, got shape {m.shape}")
