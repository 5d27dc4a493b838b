"""Distal femur as a signed distance field (right knee, anatomical frame).

Anatomical frame (mm): the origin is the centre of the medial posterior-condyle
circle, i.e. a point on the transepicondylar (flexion) axis; +x lateral, +y anterior,
+z superior (the femoral shaft runs up +z). ``knee.py`` later shifts this frame so
the volume is centred, and mirrors it for a left knee.

Pieces, all smoothly blended:
- posterior condyles: one rounded cylinder per condyle about the flexion axis, so
  a tibia rotated about that axis keeps rolling on them;
- distal-anterior condyle "bars" of larger radius that form the distal surface and
  the trochlear facets (the lateral one more prominent);
- a metaphysis whose elliptic cross-section flares from the round shaft to the
  condylar block (trumpet profile), continuing into the bowed shaft;
- epicondyles: bumps on the medial and lateral sides on the flexion axis;
- cuts: the intercondylar notch (a rounded box under the inclined Blumensaat roof)
  and the trochlear groove (a torus about the distal-anterior condyle axis).
"""

from __future__ import annotations

import math

import numpy as np

from . import shapes as S
from .params import KneeParams

Array = np.ndarray


class Femur:
    """Distal femur of one patient. Attributes are the derived geometry (mm)."""

    label = 1

    def __init__(self, p: KneeParams) -> None:
        s = p.scale
        sx = p.scale * p.width_ratio
        self.p = p
        self.rm = p.medial_condyle_radius * s
        self.rl = p.lateral_condyle_radius * s
        self.xm = -p.medial_condyle_offset * sx  # medial condyle centre (right knee: medial = -x)
        self.xl = p.lateral_condyle_offset * sx
        self.hw = 0.5 * p.condyle_width * sx
        self.zm = 0.0
        # Lateral distal condyle sits `lateral_condyle_rise` higher than the medial one.
        self.zl = self.rl - self.rm + p.lateral_condyle_rise * s
        self.joint_z = -self.rm  # lowest (medial distal) point of the femur
        # Distal-anterior bars: larger radius, axis anterior to the flexion axis,
        # same lowest point as the posterior circle of that condyle.
        self.e = 0.45 * self.rm
        self.rdm = p.distal_radius_ratio * self.rm
        self.rdl = p.distal_radius_ratio * self.rl + p.lateral_facet_height * s
        self.zbm = self.zm - self.rm + self.rdm
        self.zbl = self.zl - self.rl + self.rdl
        # Notch and trochlear groove, between the condyles, slightly lateral.
        self.x_notch = 0.5 * (self.xm + self.xl)
        self.notch_w = p.notch_width * sx
        self.x_groove = self.x_notch + 2.0 * sx
        self.groove_r = 9.0 * s
        # Metaphysis and shaft.
        self.r_shaft = p.femur_shaft_radius * s
        self.y_shaft = 0.35 * self.rm
        self.prom = p.epicondyle_prominence * sx
        # Outer medial/lateral outline of the condylar block (epicondyles included).
        self.x_out_m = self.xm - self.hw - self.prom - 1.0
        self.x_out_l = self.xl + self.hw + 0.75 * self.prom - 1.0
        self.a_dist = 0.45 * (self.x_out_l - self.x_out_m)
        self.b_dist = 1.3 * self.rm
        self.y_dist = 0.45 * self.rm
        self.z_flare0 = 0.0
        self.flare_len = p.femur_flare_length * s
        self.z_top = self.joint_z + p.femur_extent + 40.0  # beyond the volume: the scan cuts the shaft
        self.bow = p.femur_shaft_bow * s
        self.t_shaft = p.cortical_thickness_shaft
        self.t_epi = p.cortical_thickness_epiphysis
        prom = self.prom
        self.epi_m = ((self.xm - self.hw + 4.0 * sx, 2.0 * s, 4.0 * s), (4.0 * sx + prom, 11.0 * s, 12.0 * s))
        self.epi_l = ((self.xl + self.hw - 4.0 * sx, 1.0 * s, 3.0 * s), (4.0 * sx + 0.75 * prom, 10.0 * s, 11.0 * s))
        self.lo = np.array([self.xm - self.hw - prom - 4.0, -max(self.rm, self.rl) - 4.0, self.joint_z - 4.0])
        front = max(self.e + self.rdl, self.e + self.rdm, self.y_shaft + self.r_shaft + self.bow, self.y_dist + self.b_dist)
        self.hi = np.array([self.xl + self.hw + prom + 4.0, front + 4.0, self.z_top + 4.0])

    # -- shaft centre line and metaphysis cross-section, as functions of z --------
    def _section(self, z: Array) -> tuple[Array, Array, Array, Array]:
        """Centre (cx, cy) and semi-axes (a, b) of the metaphysis/shaft at height z."""
        u = np.clip((z - self.z_flare0) / self.flare_len, 0.0, 1.0)
        w = 1.0 - S.smoothstep(0.0, 1.0, u)  # wide shoulder at the condyles, concave toward the shaft
        a = self.r_shaft + (self.a_dist - self.r_shaft) * w
        b = self.r_shaft + (self.b_dist - self.r_shaft) * w
        cx = self.x_notch * w
        zs = self.z_flare0 + self.flare_len
        bow_u = np.clip((z - zs) / max(self.z_top - 40.0 - zs, 1.0), 0.0, None)
        cy = self.y_shaft + (self.y_dist - self.y_shaft) * w + self.bow * bow_u**2
        return cx, cy, a, b

    def _shaft_centre(self, z: Array) -> tuple[Array, Array]:
        zs = self.z_flare0 + self.flare_len
        bow_u = np.clip((z - zs) / max(self.z_top - 40.0 - zs, 1.0), 0.0, None)
        return 0.0 * z, self.y_shaft + self.bow * bow_u**2

    def sdf(self, x: Array, y: Array, z: Array) -> Array:
        """Signed distance (mm) to the femur surface at points (x, y, z)."""
        s = self.p.scale
        round_r = 0.4 * self.hw
        post_m = S.rounded_cylinder_x(x, y, z, (self.xm, 0.0, self.zm), self.rm, self.hw, round_r)
        post_l = S.rounded_cylinder_x(x, y, z, (self.xl, 0.0, self.zl), self.rl, self.hw, round_r)
        # Bars span from each condyle's outer side to just past the groove.
        m0, m1 = self.xm - self.hw, self.x_groove + 4.0
        l0, l1 = self.x_groove - 4.0, self.xl + self.hw
        bar_m = S.rounded_cylinder_x(x, y, z, (0.5 * (m0 + m1), self.e, self.zbm), self.rdm, 0.5 * (m1 - m0), round_r)
        bar_l = S.rounded_cylinder_x(x, y, z, (0.5 * (l0 + l1), self.e, self.zbl), self.rdl, 0.5 * (l1 - l0), round_r)
        # Bars form the distal surface and trochlear facets only: their upper half
        # would otherwise stand above the condyles as a disc.
        bar_m = S.smooth_intersection(bar_m, z - (self.zbm + 0.3 * self.rdm), 8.0 * s)
        bar_l = S.smooth_intersection(bar_l, z - (self.zbl + 0.3 * self.rdl), 8.0 * s)
        d = S.smooth_union(S.smooth_union(post_m, bar_m, 6.0 * s), S.smooth_union(post_l, bar_l, 6.0 * s), 2.0)
        for centre, radii in (self.epi_m, self.epi_l):
            d = S.smooth_union(d, S.ellipsoid(x, y, z, centre, radii), 4.0 * s)
        # Medial/lateral envelope: above the epicondyles the condylar block tapers
        # toward the metaphysis (the trumpet outline of an AP radiograph).
        t = S.smoothstep(0.1 * self.rm, 1.1 * self.rm, z)
        x_lo = self.x_out_m * (1.0 - t) + (self.xm - 0.2 * self.hw) * t
        x_hi = self.x_out_l * (1.0 - t) + (self.xl + 0.2 * self.hw) * t
        d = S.smooth_intersection(d, np.maximum(x_lo - x, x - x_hi), 4.0 * s)

        cx, cy, a, b = self._section(z)
        meta = S.ellipse_section(x, y, cx, cy, a, b)
        meta = S.smooth_intersection(meta, (-0.2 * self.rm) - z, 4.0 * s)  # stop above the distal surface
        meta = np.maximum(meta, z - self.z_top)
        d = S.smooth_union(d, meta, 8.0 * s)

        # Intercondylar notch: box under the roof line through A, inclined
        # `notch_angle` to the shaft; rounded edges make the arch of its roof.
        ang = math.radians(self.p.notch_angle)
        ay, az = self.e, self.joint_z + 0.15 * self.rm
        dy, dz = -math.sin(ang), math.cos(ang)  # roof direction: posterior-superior
        u = (y - ay) * dy + (z - az) * dz
        v = (y - ay) * dz - (z - az) * dy  # normal (cos, sin): anterior-superior side > 0
        nw = self.notch_w
        notch = S.round_box(x, u, v, (self.x_notch, 5.0, -30.0), (0.5 * nw, 45.0, 30.0), 0.42 * nw)
        d = S.smooth_subtraction(d, notch, 2.0 * s)

        # Trochlear groove: torus about the medial bar axis, only on the anterior
        # and distal faces (below the top of the trochlea).
        tube = S.torus_x(
            x, y, z, (self.x_groove, self.e, self.zbm), self.rdm + self.groove_r - self.p.trochlear_depth * s, self.groove_r
        )
        tube = S.smooth_intersection(tube, self.e - y, 3.0)
        tube = S.smooth_intersection(tube, z - (self.zbm + 0.55 * self.rdm), 5.0 * s)
        d = S.smooth_subtraction(d, tube, 3.0 * s)
        return d

    def cortical_thickness(self, x: Array, y: Array, z: Array) -> Array:
        """Cortex thickness (mm): thin at the epiphysis, full on the shaft."""
        zs0 = self.z_flare0 + 0.2 * self.flare_len
        zs1 = self.z_flare0 + 0.9 * self.flare_len
        return self.t_epi + (self.t_shaft - self.t_epi) * S.smoothstep(zs0, zs1, z)

    def marrow_weight(self, x: Array, y: Array, z: Array) -> Array:
        """Share of fatty marrow (0..1): the medullary canal of the shaft, fading into
        trabecular bone through the metaphysis."""
        cx, cy = self._shaft_centre(z)
        canal = S.ellipse_section(x, y, cx, cy, self.r_shaft, self.r_shaft) + self.t_shaft
        wr = np.clip(0.5 - canal / 2.0, 0.0, 1.0)
        wz = S.smoothstep(self.z_flare0 + 0.45 * self.flare_len, self.z_flare0 + 1.1 * self.flare_len, z)
        return wr * wz
