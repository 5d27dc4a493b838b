"""Signed-distance primitives and CSG operators, vectorised over numpy arrays.

Every primitive takes coordinate arrays ``x, y, z`` (mm, any mutually broadcastable
shapes, e.g. ``(I,1,1), (1,J,1), (1,1,K)`` for an axis-aligned box of voxels or three
full ``(I,J,K)`` arrays for a rotated one) and returns the signed distance (mm):
negative inside, positive outside. Exact where the formula allows; the ellipsoid and
the elliptic sections are first-order approximations, which is all the phantoms need
(the cortical shell is measured on these distances, so they must be metric near the
surface, and they are to within a few percent for the aspect ratios used here).
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray

# Small positive number that keeps the first-order ellipse distances finite at the
# centre line (where the gradient of the implicit function vanishes).
_EPS = 1e-6


def sphere(x: Array, y: Array, z: Array, centre: tuple[float, float, float], radius: float) -> Array:
    """Exact SDF of a sphere."""
    cx, cy, cz = centre
    return np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2) - radius


def ellipsoid(
    x: Array, y: Array, z: Array, centre: tuple[float, float, float], radii: tuple[float, float, float]
) -> Array:
    """Approximate SDF of an axis-aligned ellipsoid (Quilez's k0*(k0-1)/k1 bound).

    Exact on the surface and along the axes, within a few percent nearby.
    """
    cx, cy, cz = centre
    a, b, c = radii
    px, py, pz = (x - cx), (y - cy), (z - cz)
    k0 = np.sqrt((px / a) ** 2 + (py / b) ** 2 + (pz / c) ** 2)
    k1 = np.sqrt((px / (a * a)) ** 2 + (py / (b * b)) ** 2 + (pz / (c * c)) ** 2)
    d = k0 * (k0 - 1.0) / np.maximum(k1, _EPS)
    # The bound vanishes at the centre; inside, (k0 - 1) * r_min keeps the depth.
    return np.minimum(d, (k0 - 1.0) * min(a, b, c))


def ellipse_section(x: Array, y: Array, cx: Array | float, cy: Array | float, a: Array | float, b: Array | float) -> Array:
    """First-order distance to an ellipse in the (x, y) plane, semi-axes ``a, b``.

    The centre and semi-axes may vary with z (arrays broadcastable to ``x``), which
    makes a generalised cylinder: shafts, flaring metaphyses, the soft-tissue outline.
    ``f / |grad f|`` with ``f = rho - 1`` and ``rho`` the normalised radius.
    """
    px, py = x - cx, y - cy
    rho = np.sqrt((px / a) ** 2 + (py / b) ** 2)
    grad = np.sqrt((px / (a * a)) ** 2 + (py / (b * b)) ** 2)
    d = (rho - 1.0) * rho / np.maximum(grad, _EPS)
    # f/|grad f| vanishes on the centre line; inside, (rho - 1) * min(a, b) keeps the depth.
    return np.minimum(d, (rho - 1.0) * np.minimum(a, b))


def capsule(
    x: Array, y: Array, z: Array, a: tuple[float, float, float], b: tuple[float, float, float], radius: float
) -> Array:
    """Exact SDF of a capsule (segment a-b swept by a sphere)."""
    a_ = np.asarray(a, dtype=np.float64)
    ba = np.asarray(b, dtype=np.float64) - a_
    px, py, pz = x - a_[0], y - a_[1], z - a_[2]
    h = np.clip((px * ba[0] + py * ba[1] + pz * ba[2]) / float(ba @ ba), 0.0, 1.0)
    return np.sqrt((px - h * ba[0]) ** 2 + (py - h * ba[1]) ** 2 + (pz - h * ba[2]) ** 2) - radius


def rounded_cylinder_x(
    x: Array,
    y: Array,
    z: Array,
    centre: tuple[float, float, float],
    radius: float,
    half_length: float,
    rounding: float,
) -> Array:
    """Exact SDF of a cylinder along the x axis with rounded rims.

    ``radius`` and ``half_length`` are the outer dimensions; ``rounding`` (< both) is
    the radius of the torus that rounds the two rims.
    """
    cx, cy, cz = centre
    qr = np.sqrt((y - cy) ** 2 + (z - cz) ** 2) - radius + rounding
    qa = np.abs(x - cx) - half_length + rounding
    outside = np.sqrt(np.maximum(qr, 0.0) ** 2 + np.maximum(qa, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qr, qa), 0.0) - rounding


def round_box(
    x: Array,
    y: Array,
    z: Array,
    centre: tuple[float, float, float],
    half: tuple[float, float, float],
    rounding: float,
) -> Array:
    """Exact SDF of an axis-aligned box with rounded edges (outer half-sizes ``half``)."""
    qx = np.abs(x - centre[0]) - half[0] + rounding
    qy = np.abs(y - centre[1]) - half[1] + rounding
    qz = np.abs(z - centre[2]) - half[2] + rounding
    outside = np.sqrt(np.maximum(qx, 0.0) ** 2 + np.maximum(qy, 0.0) ** 2 + np.maximum(qz, 0.0) ** 2)
    return outside + np.minimum(np.maximum(qx, np.maximum(qy, qz)), 0.0) - rounding


def torus_x(
    x: Array, y: Array, z: Array, centre: tuple[float, float, float], major: float, minor: float
) -> Array:
    """Exact SDF of a torus whose axis is the x axis through ``centre``."""
    cx, cy, cz = centre
    q = np.sqrt((y - cy) ** 2 + (z - cz) ** 2) - major
    return np.sqrt(q * q + (x - cx) ** 2) - minor


def plane(x: Array, y: Array, z: Array, normal: tuple[float, float, float], offset: float) -> Array:
    """Signed distance to the plane ``n . p = offset`` (``normal`` is normalised here)."""
    n = np.asarray(normal, dtype=np.float64)
    n = n / np.linalg.norm(n)
    return x * n[0] + y * n[1] + z * n[2] - offset


def smooth_union(a: Array, b: Array, k: float) -> Array:
    """Polynomial smooth minimum: a fillet of size ``k`` mm where two shapes meet."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def smooth_intersection(a: Array, b: Array, k: float) -> Array:
    """Smooth maximum (rounded intersection edge of size ``k``)."""
    return -smooth_union(-a, -b, k)


def smooth_subtraction(a: Array, b: Array, k: float) -> Array:
    """``a`` minus ``b`` with a rounded edge of size ``k``."""
    return smooth_intersection(a, -b, k)


def smoothstep(edge0: float, edge1: float, t: Array) -> Array:
    """Hermite step from 0 at ``edge0`` to 1 at ``edge1`` (either order)."""
    u = np.clip((t - edge0) / (edge1 - edge0), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def rotation_x(deg: float) -> np.ndarray:
    """Right-handed rotation matrix about +x (axis 0)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_y(deg: float) -> np.ndarray:
    """Right-handed rotation matrix about +y (axis 1)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
