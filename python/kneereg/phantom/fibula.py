"""Proximal fibula as a signed distance field (right knee, tibia local frame).

The fibular head sits posterolateral, under the overhang of the lateral tibial
condyle (the proximal tibiofibular joint); a styloid apex on its posterior-lateral
top; a neck and a long shaft running down beside the tibia. ``knee.py`` keeps a
small gap to the tibia so the two labels never touch.
"""

from __future__ import annotations

import numpy as np

from . import shapes as S
from .params import KneeParams
from .tibia import Tibia

Array = np.ndarray


class Fibula:
    """Proximal fibula of one patient, placed against its tibia."""

    label = 3

    def __init__(self, p: KneeParams, tibia: Tibia) -> None:
        s = p.scale
        self.p = p
        self.rh = p.fibula_head_radius * s
        self.rs = p.fibula_shaft_radius * s
        self.head = (
            tibia.cx + 0.41 * tibia.w,
            tibia.cy - 0.36 * tibia.dep,
            float(tibia.top(tibia.x_lat, tibia.y_contact)) - p.fibula_drop * s,
        )
        hx, hy, hz = self.head
        self.apex = (hx + 0.25 * self.rh, hy - 0.3 * self.rh, hz + 0.95 * self.rh)
        self.shaft_end = (hx - 4.0 * s, hy + 5.0 * s, tibia.z_bottom)
        self.t_shaft = 0.7 * p.cortical_thickness_shaft
        self.t_epi = p.cortical_thickness_epiphysis
        r = self.rh + 6.0
        self.lo = np.array([hx - r - 4.0, hy - r, tibia.z_bottom])
        self.hi = np.array([hx + r, hy + r + 6.0, self.apex[2] + 8.0])

    def sdf(self, x: Array, y: Array, z: Array) -> Array:
        """Signed distance (mm) to the fibula surface at local points."""
        s = self.p.scale
        hx, hy, hz = self.head
        d = S.ellipsoid(x, y, z, self.head, (self.rh, 0.95 * self.rh, 1.2 * self.rh))
        d = S.smooth_union(d, S.ellipsoid(x, y, z, self.apex, (4.0 * s, 4.0 * s, 6.0 * s)), 3.0 * s)
        neck = (hx - 1.0 * s, hy + 1.0 * s, hz - 1.6 * self.rh)
        d = S.smooth_union(d, S.capsule(x, y, z, neck, self.shaft_end, self.rs), 8.0 * s)
        return d

    def cortical_thickness(self, x: Array, y: Array, z: Array) -> Array:
        hz = self.head[2]
        return self.t_epi + (self.t_shaft - self.t_epi) * S.smoothstep(hz - 1.5 * self.rh, hz - 4.0 * self.rh, z)

    def marrow_weight(self, x: Array, y: Array, z: Array) -> Array:
        hz = self.head[2]
        return 0.6 * S.smoothstep(hz - 2.0 * self.rh, hz - 5.0 * self.rh, z) + 0.0 * x
