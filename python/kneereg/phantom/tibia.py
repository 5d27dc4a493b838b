"""Proximal tibia as a signed distance field (right knee, tibia local frame).

The local frame coincides with the femur's anatomical frame at full extension and
neutral alignment (origin on the flexion axis, +x lateral, +y anterior, +z superior);
``knee.py`` places it by flexion and varus/valgus. Pieces: a plateau block of
elliptic cross-section with a sloped, slightly varus top (medial facet dished, a
posterior intercondylar notch), the two intercondylar tubercles (eminence), a
metaphysis flaring into the shaft, the tibial tuberosity, and the medullary canal.
"""

from __future__ import annotations

import math

import numpy as np

from . import shapes as S
from .femur import Femur
from .params import KneeParams

Array = np.ndarray


class Tibia:
    """Proximal tibia of one patient, fitted under its femur."""

    label = 2

    def __init__(self, p: KneeParams, femur: Femur) -> None:
        s = p.scale
        sx = p.scale * p.width_ratio
        self.p = p
        self.w = p.plateau_width * sx
        self.dep = p.plateau_depth * s
        # The femur's lowest region spans y in [0, e]; the plateau contact is its middle.
        self.y_contact = 0.5 * femur.e
        self.x_mid = femur.x_notch
        self.x_med = femur.xm
        self.x_lat = femur.xl
        self.z_plateau = femur.joint_z - p.joint_gap * s  # medial contact height
        self.slope = math.tan(math.radians(p.tibial_slope))
        # Plateau tilted like the femoral joint line (lateral higher), so the bone
        # axis stays perpendicular to the femoral shaft at neutral alignment.
        self.tilt = (femur.zl - femur.rl - femur.joint_z) / (femur.xl - femur.xm)
        self.cx = self.x_mid
        self.cy = self.y_contact + 0.08 * self.dep
        self.shaft_cx = self.x_mid - 0.04 * self.w
        self.shaft_cy = self.cy + 0.06 * self.dep
        self.r_shaft = p.tibia_shaft_radius * s
        self.flare0 = 10.0 * s  # plateau block height before the metaphysis narrows
        self.flare_len = 60.0 * s
        self.z_bottom = self.z_plateau - p.tibia_extent / math.cos(math.radians(30.0)) - 60.0
        self.bow = p.tibia_shaft_bow * s
        self.notch_w = femur.notch_w
        self.t_shaft = p.cortical_thickness_shaft
        self.t_epi = p.cortical_thickness_epiphysis
        self.z_tub = self.z_plateau - 28.0 * s
        self.lo = np.array([self.cx - 0.5 * self.w - 4.0, self.cy - 0.5 * self.dep - 4.0, self.z_bottom])
        self.hi = np.array(
            [self.cx + 0.5 * self.w + 4.0, self.cy + 0.5 * self.dep + p.tuberosity_prominence * s + 8.0, self.z_plateau + 4.0 + p.eminence_height * s]
        )

    def top(self, x: Array, y: Array) -> Array:
        """Height of the (flat, sloped) plateau plane at (x, y)."""
        return self.z_plateau + (y - self.y_contact) * self.slope + (x - self.x_med) * self.tilt

    def _section(self, z: Array) -> tuple[Array, Array, Array, Array]:
        depth = self.z_plateau - z
        u = np.clip((depth - self.flare0) / self.flare_len, 0.0, 1.0)
        w = 1.0 - S.smoothstep(0.0, 1.0, u) ** 0.7  # narrows fast under the condyles
        a = 0.9 * self.r_shaft + (0.5 * self.w - 0.9 * self.r_shaft) * w
        b = 1.1 * self.r_shaft + (0.5 * self.dep - 1.1 * self.r_shaft) * w
        bow_u = np.clip((depth - self.flare0 - self.flare_len) / 100.0, 0.0, None)
        cx = self.shaft_cx + (self.cx - self.shaft_cx) * w + self.bow * bow_u**2
        cy = self.shaft_cy + (self.cy - self.shaft_cy) * w
        return cx, cy, a, b

    def sdf(self, x: Array, y: Array, z: Array) -> Array:
        """Signed distance (mm) to the tibia surface at local points (x, y, z)."""
        p, s = self.p, self.p.scale
        cx, cy, a, b = self._section(z)
        d = S.ellipse_section(x, y, cx, cy, a, b)
        d = S.smooth_intersection(d, z - self.top(x, y), 2.5 * s)
        d = np.maximum(d, self.z_bottom - z)
        # Posterior intercondylar area: the plateau is kidney-shaped from above.
        post = S.ellipse_section(x, y, self.x_mid, self.cy - 0.5 * self.dep, 8.0 * s, 9.0 * s)
        post = np.maximum(post, (self.z_plateau - 25.0 * s) - z)
        d = S.smooth_subtraction(d, post, 3.0 * s)
        # Medial facet: a shallow dish (concave); the lateral facet stays flat.
        rs = 45.0 * s
        zc = self.z_plateau + rs - p.medial_plateau_concavity * s
        d = S.smooth_subtraction(d, S.sphere(x, y, z, (self.x_med, self.y_contact, zc), rs), 2.0)
        # Intercondylar tubercles, kept well inside the femoral notch.
        for sign, h in ((-1.0, 1.0), (1.0, 0.8)):
            xc = self.x_mid + sign * 0.18 * self.notch_w
            zt = self.z_plateau + (xc - self.x_med) * self.tilt
            tub = S.ellipsoid(x, y, z, (xc, self.y_contact + 2.0 * s, zt), (0.17 * self.notch_w, 7.0 * s, h * p.eminence_height * s))
            d = S.smooth_union(d, tub, 3.0 * s)
        # Tuberosity: anterior bump below the plateau, slightly lateral.
        cxt, cyt, at, bt = self._section(np.float32(self.z_tub))
        ry = 6.0 * s
        yt = float(cyt + bt) + p.tuberosity_prominence * s - ry
        tub = S.ellipsoid(x, y, z, (self.x_mid + 0.06 * self.w, yt, self.z_tub), (11.0 * s, ry, 16.0 * s))
        d = S.smooth_union(d, tub, 6.0 * s)
        return d

    def cortical_thickness(self, x: Array, y: Array, z: Array) -> Array:
        depth = self.z_plateau - z
        return self.t_epi + (self.t_shaft - self.t_epi) * S.smoothstep(self.flare0 + 20.0, self.flare0 + self.flare_len, depth)

    def marrow_weight(self, x: Array, y: Array, z: Array) -> Array:
        depth = self.z_plateau - z
        bow_u = np.clip((depth - self.flare0 - self.flare_len) / 100.0, 0.0, None)
        canal = S.ellipse_section(x, y, self.shaft_cx + self.bow * bow_u**2, self.shaft_cy, 0.9 * self.r_shaft, 1.1 * self.r_shaft)
        wr = np.clip(0.5 - (canal + self.t_shaft) / 2.0, 0.0, 1.0)
        return wr * S.smoothstep(self.flare0 + 40.0, self.flare0 + self.flare_len + 20.0, depth)
