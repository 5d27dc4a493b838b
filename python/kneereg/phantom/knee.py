"""Assemble a whole procedural knee: CT-like HU volume, label map and landmarks.

Frames (DESIGN.md, binding). The array axes are the bone-frame axes:
axis 0 = medial-lateral, axis 1 = posterior -> anterior, axis 2 = inferior ->
superior (the femoral shaft runs toward +axis 2; the tibia and fibula are below).
Voxel (i, j, k) has its centre at ``origin + (i, j, k) * spacing`` (mm) and the
volume is centred on 0: ``origin = -(shape - 1) / 2 * spacing``. The knee joint
line lies near the middle of axis 2 (``(tibia_extent - femur_extent) / 2`` mm from
the centre, at most a few cm).

Side. A **right** knee has its lateral side toward **+axis 0** (in RAS, +x is the
patient's right, and a right knee's lateral side faces the patient's right). A
**left** knee is the exact mirror image along axis 0: the same parameters with
``side='left'`` give ``hu[::-1]``, ``labels[::-1]`` and landmarks with x negated.
Landmark names stay anatomical (``medial_*`` is toward the midline on either side).

Construction (right knee): each bone is a signed distance field (femur.py,
tibia.py, fibula.py, patella.py) evaluated only on the grid sub-box its bounding box
covers, in its own local frame: flexion rotates the tibia and fibula about the
transepicondylar axis (x axis through the posterior-condyle centre), varus/valgus
about the anterior-posterior axis through the loaded condyle's contact point; the
patella turns by 70% of the flexion and is seated on the trochlea with a cartilage
gap. Tissue HU and partial volume: tissue.py. Soft tissue (skin, subcutaneous fat,
muscle with fat septa, popliteal and infrapatellar fat pads, patellar and
quadriceps tendons) follows the thigh in the femur frame and the calf in the tibia
frame; without it everything outside the bones is air.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import shapes as S
from . import tissue
from .femur import Femur
from .fibula import Fibula
from .grid import Grid, Rigid
from .params import KneeParams
from .patella import Patella
from .tibia import Tibia

Array = np.ndarray

LABELS = {"background": 0, "femur": 1, "tibia": 2, "fibula": 3, "patella": 4}
FEMORAL_LANDMARKS = (
    "medial_epicondyle",
    "lateral_epicondyle",
    "medial_posterior_condyle",
    "lateral_posterior_condyle",
    "medial_distal_condyle",
    "lateral_distal_condyle",
)
PATELLA_FLEXION_SHARE = 0.7  # patellar rotation per degree of knee flexion
FIBULA_GAP_MM = 1.0  # bone gap kept between fibular head and tibia (joint space)


@dataclass
class Knee:
    """One procedural patient.

    hu: (I, J, K) float32 Hounsfield units (air -1000).
    labels: (I, J, K) uint8, 0 background, 1 femur, 2 tibia, 3 fibula, 4 patella.
    spacing: voxel size (mm) along the three axes.
    origin: (3,) float64, bone-frame position (mm) of voxel (0, 0, 0)'s centre.
    landmarks: name -> (3,) float64, bone frame, mm.
    params: the parameters it was built from.
    """

    hu: np.ndarray
    labels: np.ndarray
    spacing: tuple[float, float, float]
    origin: np.ndarray
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)
    params: KneeParams = field(default_factory=KneeParams)

    @property
    def affine(self) -> np.ndarray:
        """4x4 voxel -> bone frame (= NIfTI world) matrix: diag(spacing), translation origin."""
        a = np.diag([*self.spacing, 1.0])
        a[:3, 3] = self.origin
        return a

    def voxel_of(self, point: np.ndarray) -> tuple[int, int, int]:
        """Nearest voxel index of a bone-frame point (mm)."""
        idx = np.rint((np.asarray(point) - self.origin) / np.asarray(self.spacing)).astype(int)
        return int(idx[0]), int(idx[1]), int(idx[2])


def _as_spacing(spacing: float | tuple[float, float, float]) -> tuple[float, float, float]:
    if np.isscalar(spacing):
        sp = (float(spacing),) * 3  # type: ignore[arg-type]
    else:
        sp = tuple(float(v) for v in spacing)  # type: ignore[union-attr]
        if len(sp) != 3:
            raise ValueError(f"spacing must be a number or 3 numbers, got {spacing!r}")
    if not all(np.isfinite(v) and v > 0 for v in sp):
        raise ValueError(f"spacing must be > 0 mm, got {spacing!r}")
    if max(sp) > 5.0:
        raise ValueError(f"spacing {spacing!r} mm is too coarse for a knee (at most 5 mm)")
    return sp  # type: ignore[return-value]


class _Limb:
    """Skin outline of thigh (femur frame) and calf (tibia frame), joined at the
    plane bisecting the flexion angle (each piece runs OVERLAP mm past it, so the
    union has no seam)."""

    OVERLAP = 4.0

    def __init__(self, p: KneeParams, femur: Femur, tibia: Tibia, patella_front: float, tibia_pose: Rigid) -> None:
        s, fat, bulk = p.scale, p.fat_thickness, p.muscle_bulk
        self.p, self.tibia_pose = p, tibia_pose
        self.jz = femur.joint_z
        x0 = femur.x_notch - 2.0 * s  # more soft tissue medially (vastus medialis, pes)
        a_k = 0.5 * (femur.x_out_l - femur.x_out_m) + 8.0 * s * bulk + fat
        y_front = patella_front + 3.0 + 0.6 * fat
        y_back = -femur.rm - 22.0 * s * bulk - fat
        self.knee = (x0, 0.5 * (y_front + y_back), a_k, 0.5 * (y_front - y_back))
        self.thigh = (x0, femur.y_shaft - 5.0 * s, 60.0 * s * bulk + fat, 58.0 * s * bulk + fat)
        self.calf = (tibia.shaft_cx + 3.0 * s, tibia.shaft_cy - 24.0 * s, 46.0 * s * bulk + fat, 50.0 * s * bulk + fat)
        half = math.radians(p.flexion) / 2.0
        self.normal = (0.0, math.sin(half), math.cos(half))

    @staticmethod
    def _profile(t: Array, a: tuple[float, ...], b: tuple[float, ...]) -> list[Array]:
        return [ai + (bi - ai) * t for ai, bi in zip(a, b)]

    def thigh_sdf(self, x: Array, y: Array, z: Array) -> Array:
        t = S.smoothstep(self.jz + 20.0, self.jz + 110.0, z)
        cx, cy, a, b = self._profile(t, self.knee, self.thigh)
        d = S.ellipse_section(x, y, cx, cy, a, b)
        # A hard cut (not max with the plane, which would cap the depth below the skin).
        return np.where(y * self.normal[1] + z * self.normal[2] >= -self.OVERLAP, d, np.float32(1e3))

    def calf_sdf(self, xl: Array, yl: Array, zl: Array, x: Array, y: Array, z: Array) -> Array:
        """Calf outline from local tibia coordinates (xl, yl, zl); (x, y, z) world."""
        t = S.smoothstep(self.jz - 10.0, self.jz - 110.0, zl)
        cx, cy, a, b = self._profile(t, self.knee, self.calf)
        d = S.ellipse_section(xl, yl, cx, cy, a, b)
        return np.where(y * self.normal[1] + z * self.normal[2] <= self.OVERLAP, d, np.float32(1e3))

    def rim(self, z_lo: float, z_hi: float) -> np.ndarray:
        """(N, 3) points on the skin outline between world heights z_lo and z_hi."""
        ang = np.linspace(0.0, 2.0 * np.pi, 72, endpoint=False)
        pts = []
        for z in np.linspace(z_lo, z_hi, 40):
            t = float(S.smoothstep(self.jz + 20.0, self.jz + 110.0, np.float64(z)))
            cx, cy, a, b = self._profile(np.float64(t), self.knee, self.thigh)
            pts.append(np.stack([cx + a * np.cos(ang), cy + b * np.sin(ang), np.full_like(ang, z)], axis=1))
        span = (z_hi - z_lo) / max(math.cos(math.radians(self.p.flexion)), 0.5) + 60.0
        for zl in np.linspace(self.jz + 25.0, self.jz - span, 60):
            t = float(S.smoothstep(self.jz - 10.0, self.jz - 110.0, np.float64(zl)))
            cx, cy, a, b = self._profile(np.float64(t), self.knee, self.calf)
            local = np.stack([cx + a * np.cos(ang), cy + b * np.sin(ang), np.full_like(ang, zl)], axis=1)
            pts.append(self.tibia_pose.apply(local))
        allp = np.concatenate(pts)
        return allp[(allp[:, 2] >= z_lo) & (allp[:, 2] <= z_hi)]


def _surface_along(sdf_fn, start: np.ndarray, direction: np.ndarray, t_max: float = 60.0, step: float = 0.05) -> np.ndarray:
    """First zero crossing of ``sdf_fn`` going from the inside point ``start``
    along ``direction`` (linear interpolation between samples)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    ts = np.arange(0.0, t_max, step)
    pts = start[None, :] + ts[:, None] * d[None, :]
    v = np.asarray(sdf_fn(pts[:, 0], pts[:, 1], pts[:, 2]), dtype=np.float64)
    out = np.nonzero(v >= 0.0)[0]
    if out.size == 0 or out[0] == 0:
        raise RuntimeError(f"landmark search from {start} along {d} found no surface crossing")
    i = out[0]
    t = ts[i - 1] + step * (-v[i - 1]) / (v[i] - v[i - 1])
    return start + t * d


def _femur_landmarks(femur: Femur, sdf_box: Array, axes: tuple[Array, Array, Array], voxel: float) -> dict[str, np.ndarray]:
    """Six femoral landmarks: extreme points of the bone in its medial/lateral,
    posterior and distal directions within each condyle, pushed to the surface."""
    x, y, z = axes
    inside = sdf_box < 0.0
    rm = femur.rm
    half_notch = 0.5 * femur.notch_w
    regions = {
        "epicondyle": (z >= -0.6 * rm) & (z <= 0.9 * rm) & (y >= -0.7 * rm),
        "medial": x <= femur.x_notch - half_notch,
        "lateral": x >= femur.x_notch + half_notch,
    }
    low = z <= 0.5 * rm
    specs = {
        "medial_epicondyle": (regions["epicondyle"], (-1.0, 0.0, 0.0)),
        "lateral_epicondyle": (regions["epicondyle"], (1.0, 0.0, 0.0)),
        "medial_posterior_condyle": (regions["medial"] & low, (0.0, -1.0, 0.0)),
        "lateral_posterior_condyle": (regions["lateral"] & low, (0.0, -1.0, 0.0)),
        "medial_distal_condyle": (regions["medial"] & low, (0.0, 0.0, -1.0)),
        "lateral_distal_condyle": (regions["lateral"] & low, (0.0, 0.0, -1.0)),
    }
    out = {}
    for name, (region, direction) in specs.items():
        m = inside & region
        proj = x * direction[0] + y * direction[1] + z * direction[2]
        vals = np.where(m, proj, -np.inf)
        best = vals.max()
        if not np.isfinite(best):
            raise RuntimeError(f"femur has no voxels in the region of {name}")
        # Ties (a flat distal face): the middle of the extreme voxel layer.
        ii, jj, kk = np.nonzero(vals >= best - 0.5 * voxel)
        pts = np.stack([x.ravel()[ii], y.ravel()[jj], z.ravel()[kk]], axis=1).astype(np.float64)
        centre = pts.mean(axis=0)
        start = pts[np.argmin(((pts - centre) ** 2).sum(axis=1))].astype(np.float64)
        # Start a little deeper so the march begins inside the continuous surface.
        start = start - np.asarray(direction) * voxel
        out[name] = _surface_along(femur.sdf, start, np.asarray(direction), t_max=4.0 * voxel + 10.0)
    return out


def _seat_patella(patella: Patella, femur: Femur, rotation: np.ndarray, centre: np.ndarray, gap: float) -> Rigid:
    """Slide the patella toward the flexion axis until its posterior surface is
    ``gap`` mm (cartilage) from the femur.

    Distances are measured between surface point clouds (KD-tree), not with the
    femur's SDF, which only bounds the distance near its subtracted groove.
    """
    from scipy.spatial import cKDTree

    g = np.arange(-patella.a - 2, patella.a + 2, 1.0)
    gx, gy, gz = np.meshgrid(g, g, g, indexing="ij")
    d = patella.sdf(gx, gy, gz)
    sel = (np.abs(d) < 0.6) & (gy < -0.2 * patella.b)
    local = np.stack([gx[sel], gy[sel], gz[sel]], axis=1)
    # Femur surface over the trochlea and the anterior distal condyles.
    fx = np.arange(femur.xm - femur.hw - 2.0, femur.xl + femur.hw + 2.0, 1.0)
    fy = np.arange(0.0, femur.hi[1], 1.0)  # the patella never reaches the posterior half
    fz = np.arange(femur.joint_z - 2.0, femur.joint_z + 100.0, 1.0)
    fd = femur.sdf(fx[:, None, None], fy[None, :, None], fz[None, None, :])
    ii, jj, kk = np.nonzero(np.abs(fd) < 0.55)
    tree = cKDTree(np.stack([fx[ii], fy[jj], fz[kk]], axis=1))
    c = np.asarray(centre, dtype=np.float64).copy()
    for _ in range(6):
        w = Rigid(rotation, c).apply(local)
        shift = float(tree.query(w)[0].min()) - gap
        radial = np.array([0.0, c[1], c[2]])
        c = c - shift * radial / np.linalg.norm(radial)
        if abs(shift) < 0.1:
            break
    return Rigid(rotation, c)


def make_knee(
    params_or_seed: KneeParams | int, spacing: float | tuple[float, float, float] = 1.0, soft_tissue: bool = True
) -> Knee:
    """Build one procedural knee.

    Args:
        params_or_seed: a ``KneeParams`` or an int seed for ``KneeParams.sample``.
        spacing: voxel size in mm (one number or three), 0 < spacing <= 5.
        soft_tissue: add muscle, fat and skin (also requires ``params.soft_tissue``);
            False leaves air around the bones. The grid is the same either way.

    Returns:
        ``Knee`` with ``hu`` (I,J,K) float32, ``labels`` (I,J,K) uint8, spacing,
        origin and landmarks in the bone frame (module docstring).

    Example::

        knee = make_knee(7, spacing=1.0)
        knee.hu.shape, knee.landmarks["medial_epicondyle"]
    """
    if isinstance(params_or_seed, KneeParams):
        p = params_or_seed
    elif isinstance(params_or_seed, (int, np.integer)) and not isinstance(params_or_seed, bool):
        p = KneeParams.sample(int(params_or_seed))
    else:
        raise ValueError(f"params_or_seed must be KneeParams or an int seed, got {params_or_seed!r}")
    sp = _as_spacing(spacing)
    voxel = float(np.mean(sp))
    with_soft = bool(soft_tissue) and p.soft_tissue
    rng = np.random.default_rng(p.texture_seed)
    s = p.scale

    femur = Femur(p)
    tibia = Tibia(p, femur)
    fibula = Fibula(p, tibia)
    patella = Patella(p)

    # Joint pose: varus/valgus about the AP axis through the loaded condyle's
    # contact (so the other side opens instead of interpenetrating), then flexion
    # about the transepicondylar axis (the x axis through the origin).
    pivot_x = femur.xm if p.varus_valgus >= 0 else femur.xl
    pivot = np.array([pivot_x, tibia.y_contact, float(tibia.top(pivot_x, tibia.y_contact))])
    varus = Rigid.about(S.rotation_y(p.varus_valgus), pivot)
    flex = Rigid(S.rotation_x(-p.flexion), np.zeros(3))
    tibia_pose = flex.compose(varus)

    # Patella: Insall-Salvati ~1 (tendon ~ patella height) above the tuberosity.
    pz0 = tibia.z_tub + 8.0 * s + 0.95 * 2.0 * patella.c + patella.c + p.patella_alta * s
    p_rot = S.rotation_x(-PATELLA_FLEXION_SHARE * p.flexion)
    p_start = p_rot @ np.array([femur.x_groove - patella.ridge_x, femur.e + femur.rdl + patella.b + 15.0, pz0])
    patella_pose = _seat_patella(patella, femur, p_rot, p_start, gap=3.5 * s)
    patella_front = femur.e + femur.rdl + 4.0 * s + 2.0 * patella.b

    # Grid: covers the limb (soft tissue or not, so the two variants align), the
    # femur from the joint line up `femur_extent`, the tibia down `tibia_extent`.
    limb = _Limb(p, femur, tibia, patella_front, tibia_pose)
    z_lo, z_hi = femur.joint_z - p.tibia_extent, femur.joint_z + p.femur_extent
    rim = limb.rim(z_lo, z_hi)
    lo = np.array([rim[:, 0].min() - 6.0, rim[:, 1].min() - 6.0, z_lo])
    hi = np.array([rim[:, 0].max() + 6.0, rim[:, 1].max() + 6.0, z_hi])
    shape = tuple(int(np.ceil((hi[a] - lo[a]) / sp[a] - 1e-6)) + 1 for a in range(3))
    centre = 0.5 * (lo + hi)
    origin_bone = -(np.asarray(shape) - 1) / 2.0 * np.asarray(sp)
    grid = Grid(shape, sp, origin_bone + centre)  # anatomical-frame grid

    labels = np.zeros(shape, dtype=np.uint8)
    if with_soft:
        x, y, z = grid.axes((slice(0, shape[0]), slice(0, shape[1]), slice(0, shape[2])))
        thigh = limb.thigh_sdf(x, y, z)
        xl, yl, zl = grid.local_coords((slice(0, shape[0]), slice(0, shape[1]), slice(0, shape[2])), tibia_pose)
        body = np.minimum(thigh, limb.calf_sdf(xl, yl, zl, x, y, z))
        del thigh, xl, yl, zl
        septa = tissue.smooth_noise(rng, shape, sp, 10.0)
        # Fat pads (popliteal, infrapatellar): evaluated on their own sub-box.
        extra_fat = np.zeros(shape, dtype=np.float32)
        for c, r in (
            ((femur.x_notch, -femur.rm - 8.0 * s, femur.joint_z + 18.0 * s), (17.0 * s, 11.0 * s, 38.0 * s)),
            ((femur.x_groove, femur.e + 0.85 * femur.rdm, femur.joint_z - 2.0 * s), (15.0 * s, 8.0 * s, 13.0 * s)),
        ):
            box = grid.box(np.subtract(c, r) - 3.0, np.add(c, r) + 3.0)
            if box is not None:
                bx, by, bz = grid.axes(box)
                extra_fat[box] = np.maximum(extra_fat[box], np.clip(0.5 - S.ellipsoid(bx, by, bz, c, r) / 3.0, 0.0, 1.0))
        hu = tissue.soft_tissue_hu(-body, septa, extra_fat, p, voxel)
        del extra_fat, septa
        # Tendons: patellar (lower pole -> tuberosity) and quadriceps (upper pole -> up).
        lower = patella_pose.apply(np.array([0.0, 0.2 * patella.b, -0.85 * patella.c]))
        _, cyt, _, bt = tibia._section(np.float32(tibia.z_tub))
        tub = tibia_pose.apply(np.array([tibia.x_mid + 0.06 * tibia.w, float(cyt + bt) + p.tuberosity_prominence * s - 3.0, tibia.z_tub + 6.0 * s]))
        upper = patella_pose.apply(np.array([0.0, 0.2 * patella.b, 0.85 * patella.c]))
        quad_top = np.array([femur.x_groove, femur.y_shaft + femur.r_shaft + 8.0 * s, upper[2] + 60.0 * s])
        tissue.paint_tendons(hu, grid, body, ((lower, tub, 4.5 * s), (upper, quad_top, 5.0 * s)), voxel)
        del body
    else:
        hu = np.full(shape, tissue.AIR_HU, dtype=np.float32)

    femur_sdf_box = None
    femur_axes = None
    for bone, pose in ((femur, Rigid.identity()), (tibia, tibia_pose), (patella, patella_pose), (fibula, tibia_pose)):
        wlo, whi = pose.world_box(bone.lo, bone.hi)
        box = grid.box(wlo - 2.0 * voxel, whi + 2.0 * voxel)
        if box is None:
            raise RuntimeError(f"{type(bone).__name__.lower()} lies outside the volume")
        x, y, z = grid.local_coords(box, pose)
        d = bone.sdf(x, y, z)
        if bone is fibula:
            d = np.maximum(d, FIBULA_GAP_MM - tibia.sdf(x, y, z))  # proximal tibiofibular joint space
        if bone is femur:
            femur_sdf_box, femur_axes = d, (x, y, z)
        sub_shape = d.shape
        texture = tissue.band_noise(rng, sub_shape, sp, 0.7, 2.5)
        thick = np.broadcast_to(bone.cortical_thickness(x, y, z), sub_shape)
        marrow = np.broadcast_to(bone.marrow_weight(x, y, z), sub_shape)
        bh = tissue.bone_hu(d, thick, marrow, texture, p, voxel)
        share = np.clip(0.5 - d / voxel, 0.0, 1.0)
        hu[box] = hu[box] + share * (bh - hu[box])
        lab = labels[box]
        lab[(d < 0.0) & (lab == 0)] = bone.label
        del x, y, z, d, texture, thick, marrow, bh, share

    body_mask = hu > -995.0
    hu += body_mask * (tissue.CT_NOISE_HU * rng.standard_normal(shape, dtype=np.float32))
    np.clip(hu, -1024.0, 3071.0, out=hu)

    # Landmarks (anatomical frame), then to the centred bone frame.
    assert femur_sdf_box is not None and femur_axes is not None
    lms = _femur_landmarks(femur, femur_sdf_box, femur_axes, voxel)
    tl = {
        "medial_tibial_plateau": (np.array([femur.xm, tibia.y_contact, tibia.z_plateau - 8.0]), (0.0, 0.0, 1.0), tibia),
        "lateral_tibial_plateau": (np.array([femur.xl, tibia.y_contact, tibia.z_plateau - 8.0]), (0.0, 0.0, 1.0), tibia),
        "tibial_tuberosity": (np.array([tibia.x_mid + 0.06 * tibia.w, tibia.cy, tibia.z_tub]), (0.0, 1.0, 0.0), tibia),
        "fibular_head": (np.asarray(fibula.head, dtype=np.float64), (0.0, 0.0, 1.0), fibula),
    }
    for name, (start, direction, bone) in tl.items():
        lms[name] = tibia_pose.apply(_surface_along(bone.sdf, start, np.asarray(direction)))
    lms["patella_center"] = patella_pose.translation.copy()
    landmarks = {k: np.asarray(v, dtype=np.float64) - centre for k, v in lms.items()}

    if p.side == "left":
        hu = np.ascontiguousarray(hu[::-1])
        labels = np.ascontiguousarray(labels[::-1])
        for v in landmarks.values():
            v[0] = -v[0]
    return Knee(hu=hu, labels=labels, spacing=sp, origin=origin_bone.astype(np.float64), landmarks=landmarks, params=p)
