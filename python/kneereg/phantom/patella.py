"""Patella as a signed distance field (its own local frame, centred on the bone).

Local axes match the femur's at full extension (+x lateral, +y anterior, +z
superior). An ovoid, wider above than at the inferior apex, with a flattened
anterior face and a posterior articular surface of two facets meeting at a median
ridge (the lateral facet the broader, so the ridge is medial of centre); the ridge
runs in the femoral trochlear groove. ``knee.py`` rotates it with flexion and seats
it on the trochlea.
"""

from __future__ import annotations

import math

import numpy as np

from . import shapes as S
from .params import KneeParams

Array = np.ndarray


class Patella:
    """Patella of one patient."""

    label = 4

    def __init__(self, p: KneeParams) -> None:
        s = p.scale
        sx = p.scale * p.width_ratio
        self.p = p
        self.a = 0.5 * p.patella_width * sx
        self.b = 0.5 * p.patella_thickness * s
        self.c = 0.5 * p.patella_height * s
        self.ridge_x = -0.1 * self.a
        self.t = 1.2 * p.cortical_thickness_epiphysis
        r = max(self.a, self.b, self.c) + 3.0
        self.lo = np.array([-r, -r, -r])
        self.hi = np.array([r, r, r])

    def sdf(self, x: Array, y: Array, z: Array) -> Array:
        """Signed distance (mm) to the patella surface at local points."""
        s = self.p.scale
        # Taper toward the inferior apex: narrower in x below the centre.
        taper = 1.0 - 0.3 * np.clip(-z / self.c, 0.0, 1.0)
        d = S.ellipsoid(x / taper, y, z, (0.0, 0.0, 0.0), (self.a, self.b, self.c)) * (0.5 + 0.5 * taper)
        d = S.smooth_intersection(d, y - 0.85 * self.b, 3.0 * s)  # flatter anterior face
        ry = -0.97 * self.b  # the ridge's posterior position
        for sign, ang in ((-1.0, 24.0), (1.0, 17.0)):
            n = (sign * math.sin(math.radians(ang)), -math.cos(math.radians(ang)), 0.0)
            off = n[0] * self.ridge_x + n[1] * ry
            d = S.smooth_intersection(d, S.plane(x, y, z, n, off), 2.0 * s)
        return d

    def cortical_thickness(self, x: Array, y: Array, z: Array) -> Array:
        return self.t + 0.0 * x

    def marrow_weight(self, x: Array, y: Array, z: Array) -> Array:
        return 0.0 * x
