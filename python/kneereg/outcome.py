"""What registration works on and returns: the prepared CT side and the outcome."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .data.bone import BoneSample
from .geometry import Pose
from .pnp import PnPResult
from .volume import Volume

__all__ = ["PreparedCT", "Registration", "Seed"]


@dataclass
class PreparedCT:
    """The CT side of registration: a prepared bone, its points and their features."""

    bone: BoneSample
    points: np.ndarray  # (N, 3) float32, prepared bone frame (mm)
    features: np.ndarray  # (N, d) float32
    key: str  # content hash (CT, labels, bone, model, sampling)
    context: Volume | None = None  # soft tissue around the bone (refine_volume="tissue")
    others: list[tuple[str, Volume]] = field(default_factory=list)  # the other bones' contrast at the CT posture (other_bones)
    mirror: "PreparedCT | None" = None  # the CT mirrored left-right, prepared alike: the side check's rival (VerifyOptions.check_side)
    femur_frame: np.ndarray | None = None  # (4, 4) the femur's anatomical frame in the prepared frame: the others' flexion starts (ScheduleOptions.others_flexion_deg)


@dataclass(frozen=True)
class Seed:
    """Where a tracked frame starts (:mod:`kneereg.track`): the previous frame's result.

    pose: prepared bone frame -> first camera; the only hypothesis (no global search).
    others: the other bones' placements relative to this bone
        (``refinement["other_bones"][name]["pose_from_posture"]``); missing ones start
        at the CT's posture.
    display_gamma: the radiographs' display map found before (same detector): it is
        undone at once, skipping the pass on the raw images and the estimate; None
        estimates it as an init-free registration does.
    first_level: refine from this pyramid level on (0: all; a seed from the previous
        frame is close, and the coarse levels are for capture range).
    place_others: refine the other bones' placements on this frame (False: render
        them where ``others`` puts them, relative to this bone, and refine this bone
        only -- for the femur two of a tracked frame's three refinements, about half its time).
    hold_tissue: render the bone's soft-tissue context held at ``pose`` while the bone is
        refined (one render per level, as the other bones are) instead of moving it with
        every probe -- the tissue box is the dearest render, and a neighbouring frame
        moves it by about a millimetre.
    refine_options: :func:`~kneereg.refine.refine_pose` keywords laid over the
        registrar's for this frame's refinements (e.g. the analytic Jacobian and one
        damped step per iteration, :data:`kneereg.track.TRACK_REFINE_OPTIONS`).
    """

    pose: Pose
    others: Mapping[str, np.ndarray] = field(default_factory=dict)
    display_gamma: float | None = None
    first_level: int = 0
    place_others: bool = True
    hold_tissue: bool = False
    refine_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.place_others, bool):
            raise ValueError(f"place_others: expected True or False, got {self.place_others!r}")
        if not isinstance(self.pose, Pose):
            raise TypeError(f"pose: expected a kneereg.Pose, got {type(self.pose).__name__}")
        if self.display_gamma is not None and not (isinstance(self.display_gamma, (int, float)) and self.display_gamma > 0):
            raise ValueError(f"display_gamma: expected a number > 0 or None, got {self.display_gamma!r}")
        if isinstance(self.first_level, bool) or not (isinstance(self.first_level, int) and self.first_level >= 0):
            raise ValueError(f"first_level: expected an integer >= 0, got {self.first_level!r}")
        from .options import check_refine_keywords

        check_refine_keywords("refine_options", self.refine_options)


@dataclass
class Registration:
    """The outcome of one registration (one or several views)."""

    success: bool
    reason: str
    pose: Pose | None  # prepared bone frame -> reference camera
    pose_ct: Pose | None  # CT frame -> reference camera
    covariance: np.ndarray | None  # (6, 6): rotation vector (rad), translation (mm)
    std_rotation_deg: np.ndarray | None  # (3,) camera x, y, z
    std_translation_mm: np.ndarray | None  # (3,) camera x, y (in-plane), z (depth)
    inliers: list[np.ndarray]  # per view, bool over that view's matches
    matches: list[dict]  # per view: uv (M, 2), points (M, 3), weights (M,), point_index (M,)
    timings_ms: dict[str, float] = field(default_factory=dict)
    pnp: PnPResult | None = None
    refinement: dict | None = None  # similarity before/after, improved, reason (refine=True)
    hypotheses: list[dict] | None = None  # with refinement and several hypotheses: each one's outcome, source (global / view / start / seed / spin) and pose_ct (4x4 list)
    verification: dict[str, float] | None = None  # the verification score's components (kneereg.verify)
    p_success: float | None = None  # calibrated P(mTRE < 5 mm); None without a calibration
    std_source: str = "pnp"  # where std_* come from: the PnP inlier scatter, or 'calibrated (<setting>)'
    std_pnp: tuple[np.ndarray, np.ndarray] | None = None  # (translation mm, rotation deg): the PnP spread std_* held before a calibration replaced them (what the verification reads)

    @property
    def std_calibrated(self) -> bool:
        """Whether std_* are a calibration's (scaled PnP spreads or its defaults), not the PnP's own."""
        return self.std_source.startswith("calibrated")

    def pose_world(self, bone_to_world: np.ndarray) -> np.ndarray | None:
        """The (4, 4) CT-world -> camera pose, given the CT's bone(CT)-frame -> world map."""
        if self.pose_ct is None:
            return None
        return self.pose_ct.matrix @ np.linalg.inv(bone_to_world)
