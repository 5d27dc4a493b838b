"""A tiny analytic "knee" for tests and quick examples (milliseconds to build).

Not anatomy: a femur-like label 1 (cortical-shell shaft on an asymmetric distal
bulb with two unequal condyles and a side knob) and a patella-like label 4 (an
ellipsoid in front), with per-seed size jitter, in HU on a small grid. Use
:mod:`kneereg.phantom` for realistic training data; this exists so that the
training loop can be exercised in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SyntheticKnee:
    """Same fields as the phantom's ``Knee``: ``hu`` and ``labels`` ``(I, J, K)``,
    ``spacing`` (3,), ``origin`` (3,) of voxel (0, 0, 0)."""

    hu: np.ndarray
    labels: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    landmarks: dict[str, list[float]] = field(default_factory=dict)


def make_synthetic_knee(seed: int = 0, spacing: float = 1.5, shape: tuple[int, int, int] = (48, 48, 64)) -> SyntheticKnee:
    """Build the analytic knee of ``seed`` on a ``shape`` grid of ``spacing`` mm."""
    rng = np.random.default_rng(seed)
    s = float(spacing)
    org = -(np.asarray(shape) - 1) / 2 * s
    x, y, z = (org[a] + np.arange(shape[a]) * s for a in range(3))
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")  # (I, J, K) mm
    k = rng.uniform(0.9, 1.1)
    # distal bulb: two condyles of different radii and a knob on the +x side
    med = ((X + 8 * k) ** 2 + (Y + 2) ** 2 + (Z + 18 * k) ** 2) <= (11 * k) ** 2
    lat = ((X - 9 * k) ** 2 + (Y + 1) ** 2 + (Z + 20 * k) ** 2) <= (9 * k) ** 2
    knob = ((X - 17 * k) ** 2 + Y**2 + (Z + 10 * k) ** 2) <= (4.5 * k) ** 2
    shaft_r = np.hypot(X - 0.1 * (Z + 30), Y)
    shaft = (shaft_r <= 8 * k) & (Z > -20 * k) & (Z < 40)
    femur = med | lat | knob | shaft
    canal = (shaft_r <= 4.5 * k) & (Z > -5 * k) & (Z < 40)
    patella = (((X - 1) / (9 * k)) ** 2 + ((Y - 19 * k) / (5 * k)) ** 2 + ((Z + 8 * k) / (11 * k)) ** 2) <= 1
    hu = np.full(shape, -1000.0, np.float32)
    hu[np.hypot(X, Y) <= 30] = 40.0  # a soft-tissue cylinder
    trab = 250.0 + 60.0 * np.sin(X / 2.0) * np.cos(Y / 2.5) * np.sin(Z / 3.0)
    hu[femur] = trab[femur]
    # cortical shell: bone voxels with a non-bone neighbour
    shell = femur & ~(np.roll(femur, 1, 0) & np.roll(femur, -1, 0) & np.roll(femur, 1, 1) & np.roll(femur, -1, 1) & np.roll(femur, 1, 2) & np.roll(femur, -1, 2))
    hu[shell] = 1500.0
    hu[femur & canal & ~shell] = 20.0
    hu[patella & ~femur] = 600.0
    labels = np.zeros(shape, np.uint8)
    labels[femur] = 1
    labels[patella & ~femur] = 4
    return SyntheticKnee(hu.astype(np.float32), labels, np.full(3, s), org)
