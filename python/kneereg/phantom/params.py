"""Per-patient parameters of the procedural knee, with their sampling ranges.

Lengths are millimetres for an average adult before ``scale`` is applied (so the
ranges read like textbook anatomy); angles are degrees. ``KneeParams.sample(seed)``
draws every field uniformly from the range written beside it, from a seeded numpy
``Generator``, so the same seed always gives the same patient.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

Side = Literal["left", "right"]

# (low, high) sampling range of every float field; the field defaults are the mid
# points, i.e. an average knee. Kept in one table so `sample`, validation and the
# docs cannot drift apart.
RANGES: dict[str, tuple[float, float]] = {
    # overall size and proportions
    "scale": (0.86, 1.14),  # isotropic size factor (small female .. large male)
    "width_ratio": (0.93, 1.07),  # extra medial-lateral factor (broad vs slender knees)
    "femur_extent": (120.0, 160.0),  # mm of femur above the joint line kept in the volume
    "tibia_extent": (100.0, 140.0),  # mm of tibia below the joint line kept in the volume
    # femur
    "femur_shaft_radius": (11.5, 14.5),  # mid-shaft outer radius
    "femur_shaft_bow": (0.0, 5.0),  # anterior bow of the shaft: offset at the top, mm
    "femur_flare_length": (55.0, 80.0),  # metaphysis: condyles -> round shaft, mm
    "medial_condyle_radius": (19.5, 23.5),  # posterior condyle radius (sagittal), medial
    "lateral_condyle_radius": (18.0, 22.0),  # posterior condyle radius, lateral
    "medial_condyle_offset": (19.0, 23.0),  # condyle centre distance from the midline
    "lateral_condyle_offset": (19.0, 23.0),
    "condyle_width": (23.0, 28.0),  # medial-lateral width of each condyle
    "lateral_condyle_rise": (1.0, 4.0),  # lateral distal condyle this much higher (valgus joint line)
    "distal_radius_ratio": (1.25, 1.5),  # distal-anterior condyle radius / posterior radius
    "notch_width": (16.0, 23.0),  # intercondylar notch width
    "notch_angle": (30.0, 45.0),  # notch roof (Blumensaat line) inclination to the shaft
    "trochlear_depth": (3.0, 8.0),  # depth of the trochlear groove below its facets
    "lateral_facet_height": (0.5, 3.0),  # lateral trochlear facet more prominent, mm
    "epicondyle_prominence": (2.5, 5.5),  # epicondyles stand this far off the condyle sides
    # tibia
    "tibia_shaft_radius": (10.5, 13.0),
    "tibia_shaft_bow": (-2.5, 2.5),  # medial(-)/lateral(+) bow at the bottom of the volume
    "plateau_width": (70.0, 82.0),  # medial-lateral width of the plateau
    "plateau_depth": (44.0, 52.0),  # anterior-posterior depth of the plateau
    "tibial_slope": (3.0, 10.0),  # posterior slope of the plateau, deg
    "medial_plateau_concavity": (1.5, 4.0),  # depth of the medial facet dish
    "eminence_height": (5.0, 9.0),  # height of the intercondylar tubercles
    "tuberosity_prominence": (4.0, 9.0),  # anterior bump of the tibial tuberosity
    "joint_gap": (4.0, 6.5),  # femur-tibia bone gap (cartilage + meniscus) at the contact
    # fibula
    "fibula_head_radius": (10.0, 13.0),
    "fibula_shaft_radius": (6.0, 8.0),
    "fibula_drop": (14.0, 22.0),  # fibular head centre below the plateau
    # patella
    "patella_width": (40.0, 50.0),
    "patella_height": (40.0, 50.0),
    "patella_thickness": (19.0, 25.0),
    "patella_alta": (-6.0, 6.0),  # +: patella higher than average (Insall-Salvati)
    # bone tissue
    "cortical_thickness_shaft": (2.5, 4.0),  # diaphyseal cortex, mm
    "cortical_thickness_epiphysis": (1.0, 1.8),  # subchondral plate / metaphyseal shell, mm
    "bone_density": (0.75, 1.2),  # multiplies bone HU (osteoporotic .. dense)
    "cortical_hu": (1300.0, 1800.0),  # cortical bone HU at density 1 (clipped 1200-1900)
    "trabecular_hu": (200.0, 380.0),  # mean trabecular HU at density 1 (clipped 150-450)
    "marrow_hu": (-50.0, 60.0),  # fatty marrow in the canals
    # soft tissue
    "fat_thickness": (5.0, 22.0),  # subcutaneous fat, mm
    "muscle_bulk": (0.85, 1.2),  # scales the thigh/calf muscle radius
    "muscle_hu": (40.0, 60.0),
    "fat_hu": (-120.0, -80.0),
    "skin_hu": (0.0, 50.0),
    # pose of the joint
    "flexion": (0.0, 30.0),  # knee flexion, deg, about the transepicondylar axis
    "varus_valgus": (-6.0, 6.0),  # +: varus (tibia's distal end toward the midline), deg
}


def _mid(name: str) -> float:
    lo, hi = RANGES[name]
    return 0.5 * (lo + hi)


def _float_field(name: str) -> Any:
    return field(default_factory=lambda: _mid(name))


@dataclass(frozen=True)
class KneeParams:
    """Every per-patient parameter of a procedural knee (defaults: an average knee).

    The range of each float field is in ``RANGES`` (and in the comment beside it
    there); ``sample`` draws uniformly from those ranges. Construct directly or via
    ``dataclasses.replace`` to build a specific knee, e.g. a 20-degree flexed one::

        p = dataclasses.replace(KneeParams.sample(3), flexion=20.0)
    """

    side: Side = "right"  # which knee; a left knee is the mirror image along axis 0
    soft_tissue: bool = True  # muscle/fat/skin around the bones (make_knee can also turn it off)
    texture_seed: int = 0  # seeds the trabecular/soft-tissue texture and CT noise
    scale: float = _float_field("scale")  # 0.86-1.14
    width_ratio: float = _float_field("width_ratio")  # 0.93-1.07
    femur_extent: float = _float_field("femur_extent")  # 120-160 mm
    tibia_extent: float = _float_field("tibia_extent")  # 100-140 mm
    femur_shaft_radius: float = _float_field("femur_shaft_radius")  # 11.5-14.5 mm
    femur_shaft_bow: float = _float_field("femur_shaft_bow")  # 0-5 mm
    femur_flare_length: float = _float_field("femur_flare_length")  # 55-80 mm
    medial_condyle_radius: float = _float_field("medial_condyle_radius")  # 19.5-23.5 mm
    lateral_condyle_radius: float = _float_field("lateral_condyle_radius")  # 18-22 mm
    medial_condyle_offset: float = _float_field("medial_condyle_offset")  # 19-23 mm
    lateral_condyle_offset: float = _float_field("lateral_condyle_offset")  # 19-23 mm
    condyle_width: float = _float_field("condyle_width")  # 23-28 mm
    lateral_condyle_rise: float = _float_field("lateral_condyle_rise")  # 1-4 mm
    distal_radius_ratio: float = _float_field("distal_radius_ratio")  # 1.25-1.5
    notch_width: float = _float_field("notch_width")  # 16-23 mm
    notch_angle: float = _float_field("notch_angle")  # 30-45 deg
    trochlear_depth: float = _float_field("trochlear_depth")  # 3-8 mm
    lateral_facet_height: float = _float_field("lateral_facet_height")  # 0.5-3 mm
    epicondyle_prominence: float = _float_field("epicondyle_prominence")  # 2.5-5.5 mm
    tibia_shaft_radius: float = _float_field("tibia_shaft_radius")  # 10.5-13 mm
    tibia_shaft_bow: float = _float_field("tibia_shaft_bow")  # -2.5-2.5 mm
    plateau_width: float = _float_field("plateau_width")  # 70-82 mm
    plateau_depth: float = _float_field("plateau_depth")  # 44-52 mm
    tibial_slope: float = _float_field("tibial_slope")  # 3-10 deg
    medial_plateau_concavity: float = _float_field("medial_plateau_concavity")  # 1.5-4 mm
    eminence_height: float = _float_field("eminence_height")  # 5-9 mm
    tuberosity_prominence: float = _float_field("tuberosity_prominence")  # 4-9 mm
    joint_gap: float = _float_field("joint_gap")  # 4-6.5 mm
    fibula_head_radius: float = _float_field("fibula_head_radius")  # 10-13 mm
    fibula_shaft_radius: float = _float_field("fibula_shaft_radius")  # 6-8 mm
    fibula_drop: float = _float_field("fibula_drop")  # 14-22 mm
    patella_width: float = _float_field("patella_width")  # 40-50 mm
    patella_height: float = _float_field("patella_height")  # 40-50 mm
    patella_thickness: float = _float_field("patella_thickness")  # 19-25 mm
    patella_alta: float = _float_field("patella_alta")  # -6-6 mm
    cortical_thickness_shaft: float = _float_field("cortical_thickness_shaft")  # 2.5-4 mm
    cortical_thickness_epiphysis: float = _float_field("cortical_thickness_epiphysis")  # 1-1.8 mm
    bone_density: float = _float_field("bone_density")  # 0.75-1.2
    cortical_hu: float = _float_field("cortical_hu")  # 1300-1800 HU
    trabecular_hu: float = _float_field("trabecular_hu")  # 200-380 HU
    marrow_hu: float = _float_field("marrow_hu")  # -50-60 HU
    fat_thickness: float = _float_field("fat_thickness")  # 5-22 mm
    muscle_bulk: float = _float_field("muscle_bulk")  # 0.85-1.2
    muscle_hu: float = _float_field("muscle_hu")  # 40-60 HU
    fat_hu: float = _float_field("fat_hu")  # -120 - -80 HU
    skin_hu: float = _float_field("skin_hu")  # 0-50 HU
    flexion: float = _float_field("flexion")  # 0-30 deg
    varus_valgus: float = _float_field("varus_valgus")  # -6-6 deg, + varus

    def __post_init__(self) -> None:
        if self.side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {self.side!r}")
        if isinstance(self.texture_seed, bool) or not isinstance(self.texture_seed, (int, np.integer)):
            raise ValueError(f"texture_seed must be an int, got {self.texture_seed!r}")
        for name, (lo, hi) in RANGES.items():
            value = getattr(self, name)
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            # Allow a margin outside the sampling range (hand-built knees, ablations)
            # but refuse values that would break the geometry.
            span = hi - lo
            if not (lo - span <= value <= hi + span) and name not in ("flexion", "varus_valgus"):
                raise ValueError(f"{name}={value!r} is far outside its range [{lo}, {hi}]")
        if not (-5.0 <= self.flexion <= 60.0):
            raise ValueError(f"flexion={self.flexion!r} deg is outside the supported -5..60")
        if not (-15.0 <= self.varus_valgus <= 15.0):
            raise ValueError(f"varus_valgus={self.varus_valgus!r} deg is outside the supported -15..15")

    @classmethod
    def sample(cls, seed: int) -> "KneeParams":
        """Draw a patient: every float field uniform in its range, side 50/50.

        Same seed -> identical parameters (a seeded ``numpy.random.Generator``).
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an int, got {seed!r} ({type(seed).__name__})")
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        rng = np.random.default_rng(int(seed))
        values: dict[str, Any] = {name: float(rng.uniform(lo, hi)) for name, (lo, hi) in RANGES.items()}
        values["side"] = "left" if rng.random() < 0.5 else "right"
        values["texture_seed"] = int(rng.integers(0, 2**31 - 1))
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (round-trips through ``from_dict``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "KneeParams":
        """Inverse of ``to_dict``; unknown keys are a ``ValueError``."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown KneeParams fields: {sorted(unknown)}")
        return cls(**d)

    def mirrored(self) -> "KneeParams":
        """The same knee on the other side."""
        return dataclasses.replace(self, side="left" if self.side == "right" else "right")
