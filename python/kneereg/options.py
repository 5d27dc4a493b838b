"""The registrar's options, one small dataclass per stage of the pipeline.

:class:`~kneereg.register.Registrar` takes them as ``match=``, ``solve=`` and
``schedule=`` or, for convenience, any of their fields as a keyword
(``Registrar(path, refine=True, hypotheses=1)``). Each field's default and meaning is
documented here once; measurements behind the defaults are in docs/registration.md.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = ["MatchOptions", "SolveOptions", "ScheduleOptions", "split_options", "check_refine_keywords", "SPIN_DEFAULTS", "REFINE_DEFAULTS", "LAST_PASS_FINE_SIGMA"]

SPIN_DEFAULTS: tuple[float, ...] = (-40.0, -20.0, 20.0, 40.0)
"""The default ``spin_deg``: the global poses err mostly by a turn about the shaft."""

REFINE_DEFAULTS: dict = {"similarity": "lgradncc", "local_sigma": (6.0, 3.0, 1.5), "max_iters": (20, 12, 12)}
"""The registrar's refinement options. Local gradient NCC (a window of 6, 3, 1.5 pixels
of the 0.25, 0.5, 1 levels) instead of :func:`~kneereg.refine.refine_pose`'s global
``"gradncc"``: in a whole-knee radiograph the display map and the soft tissue scale the
bone's contrast differently across the image, and one global gain cannot follow that;
the wide coarse windows keep capture range, and the fine level needs 12 iterations."""

LAST_PASS_FINE_SIGMA = 3.0
"""The local window (pixels) of the last pass's finest level (``last_pass_options``)."""


def check_refine_keywords(name: str, options: Mapping[str, Any]) -> None:
    """Raise ValueError unless ``options`` are :func:`~kneereg.refine.refine_pose`
    keywords a caller may set (not the ones the registrar passes itself)."""
    from .refine import refine_pose

    if not isinstance(options, Mapping):
        raise ValueError(f"{name}: expected a mapping of refine_pose keywords, got {type(options).__name__}")
    bad = {"images", "volume", "init_pose", "projectors", "view_poses", "context"} & set(options)
    if bad:
        raise ValueError(f"{name}: {sorted(bad)} are set by the registrar, not options")
    unknown = set(options) - set(inspect.signature(refine_pose).parameters)
    if unknown:
        raise ValueError(f"{name}: unknown {sorted(unknown)}; expected keyword arguments of kneereg.refine.refine_pose")


@dataclass(frozen=True)
class MatchOptions:
    """Stage 1, :mod:`kneereg.matching`: which CT points and pixels are matched.

    n_points: points sampled per CT (the 3-D side of the matching).
    min_confidence: foreground probability above which a pixel is matched.
    max_pixels: at most this many most-confident pixels per view.
    matching: ``"top1"`` (every pixel's best point) or ``"mutual"`` (keep a pixel only
        if its point's best pixel lies within ``mutual_radius_px`` of it: the
        transmission-aware mutual check; a ray has many points, so exact mutual nearest
        neighbours would discard true matches).
    mutual_radius_px: the radius (pixels) of the ``"mutual"`` check.
    """

    n_points: int = 4096
    min_confidence: float = 0.5
    max_pixels: int = 3000
    matching: str = "top1"
    mutual_radius_px: float = 2.0

    def __post_init__(self) -> None:
        if self.matching not in ("top1", "mutual"):
            raise ValueError(f"matching: expected 'top1' or 'mutual', got {self.matching!r}")
        if self.n_points <= 0 or self.max_pixels <= 0:
            raise ValueError(f"n_points and max_pixels: expected > 0, got {self.n_points}, {self.max_pixels}")
        if not 0.0 <= self.min_confidence < 1.0:
            raise ValueError(f"min_confidence: expected a probability in [0, 1), got {self.min_confidence}")


@dataclass(frozen=True)
class SolveOptions:
    """Stage 2, :mod:`kneereg.hypotheses`: the global RANSAC-PnP solve.

    threshold_px: RANSAC inlier threshold.
    ransac_iterations: RANSAC iterations per PnP solve.
    min_inlier_ratio, min_distinct_points: a solve counts as a success only if at least
        this share of matches are inliers and the inliers hold this many distinct CT
        points. Matches that collapse onto a few points (an untrained or out-of-domain
        model) can give a large consensus for a wrong pose; this turns them into
        ``success=False`` instead of a confident wrong pose.
    """

    threshold_px: float = 3.0
    ransac_iterations: int = 2000
    min_inlier_ratio: float = 0.05
    min_distinct_points: int = 24

    def __post_init__(self) -> None:
        if not (np.isfinite(self.threshold_px) and self.threshold_px > 0):
            raise ValueError(f"threshold_px: expected a threshold > 0 (pixels), got {self.threshold_px!r}")
        if self.ransac_iterations < 1:
            raise ValueError(f"ransac_iterations: expected >= 1, got {self.ransac_iterations!r}")


@dataclass(frozen=True)
class ScheduleOptions:
    """Stage 3, :mod:`kneereg.schedule`: which hypotheses are refined, and how.

    refine: polish the global pose by intensity refinement (:mod:`kneereg.refine`); kept
        only when it improves the similarity (the reason is reported).
    refine_volume: what the refinement renders. ``"tissue"`` (radiographs): the bone's
        contrast over soft tissue plus the CT's soft tissue around it
        (:func:`kneereg.data.bone.tissue_context`); ``"contrast"``: the bone's contrast
        alone; ``"attenuation"``: the bone's attenuation (bone-only DRRs).
    refine_options: keyword arguments of :func:`kneereg.refine.refine_pose`
        (``similarity``, ``local_sigma``, ``levels``, ``psf_px``, ...), laid over
        :data:`REFINE_DEFAULTS`; the field holds the merged dict. For radiographs pass
        the detector's blur, ``{"psf_px": sigma}`` (``kneereg register --psf-px``).
    min_similarity: if the best similarity reached stays below this, the registration
        is ``success=False`` (the pose does not explain the image); None: off.
    hypotheses: up to this many global poses are refined -- the best consensus, then
        the best among the matches no earlier pose explains -- and the best consensus
        is returned unless another is more similar by more than ``hypothesis_margin``.
    hypothesis_margin: how much more similar another hypothesis must be to replace the
        best consensus (near-symmetric bones score unconverged poses alike).
    spin_deg: the best consensus is also refined from copies of itself turned by these
        angles about the bone's long axis; ``()`` turns it off.
    display_gamma: the radiograph's display map (``image ~ attenuation ** gamma``),
        undone before the chosen pose is refined once more. ``"auto"`` estimates it for
        radiographs (``refine_volume="tissue"``); a number is used as given; None skips.
    context_voxel_mm: the soft-tissue context is block-averaged towards this voxel size
        when the CT is finer; None keeps the CT's.
    finish: screen every hypothesis on the coarse pyramid levels and finish only the
        best consensus and the ``finish - 1`` most similar others; None finishes all.
    merge_mm: screen every hypothesis on the coarse pyramid levels and finish one of
        each group that the screen brought together: a hypothesis within this mean
        point distance (mm) of one already to be finished (the best consensus first,
        then by screened similarity) is not finished again -- from one basin the finest
        level reaches one answer. None: off (every hypothesis finished on its own).
    other_bones: radiographs show the CT's other bones too. ``"refine"``: each group
        (tibia + fibula, the patella, the femur) placed by its own refinement before the
        last pass; ``"posture"``: they move with this bone at the CT's posture; None:
        left out.
    others_flexion_deg: the last pass places each other group from the CT's posture
        flexed by each of these angles about the femur's flexion axis (the patella by
        ``PATELLA_RATIO`` of each; :func:`kneereg.anatomy.group_flexion`; 0 is the posture
        itself), refining the start most similar to the image, instead of from the
        posture alone: a knee flexed far from its CT leaves the posture start outside
        one refinement's capture range, and the verification reads the similarity with
        the other bones in the image. Needs the femur in the label map; ``()``: off.
        Registrars follow their calibration's value (:data:`kneereg.register.CALIBRATED_SCHEDULE`).
    group_mates: the bones in a rigid group with this one (the fibula with the tibia,
        :func:`~kneereg.data.bone.group_mates`) keep their attenuation in the soft-tissue
        context, moving with the bone; off: they are water there (and, sharing the
        bone's group, are not placed either), so the tibia's DRR lacks the fibula
        that the radiograph shows beside it (docs/registration.md).
    last_pass_options: :func:`~kneereg.refine.refine_pose` options for the last pass,
        laid over ``refine_options`` (by default the finest level's local window widens
        to :data:`LAST_PASS_FINE_SIGMA`).
    view_hypotheses: with several views, each view's own best consensus competes too
        (first registered on its own view, then on all).
    min_in_view: a hypothesis that puts less than this share of the bone's points
        between the source and the detector and onto it (in its least-covered view) is
        ranked below every other: it cannot explain the image, however its similarity
        compares (:func:`kneereg.hypotheses.in_view_share`); 0 turns this off.
    """

    refine: bool = False
    refine_volume: str = "tissue"
    refine_options: Mapping[str, Any] = field(default_factory=dict)
    min_similarity: float | None = None
    hypotheses: int = 3
    hypothesis_margin: float = 0.02
    spin_deg: tuple[float, ...] = SPIN_DEFAULTS
    display_gamma: float | str | None = "auto"
    context_voxel_mm: float | None = 1.5
    finish: int | None = None
    merge_mm: float | None = None
    other_bones: str | None = "refine"
    others_flexion_deg: tuple[float, ...] = ()
    group_mates: bool = True
    last_pass_options: Mapping[str, Any] = field(default_factory=dict)
    view_hypotheses: bool = True
    min_in_view: float = 0.2

    def __post_init__(self) -> None:
        from .refine import _check_psf

        if self.refine_volume not in ("contrast", "attenuation", "tissue"):
            raise ValueError(f"refine_volume: expected 'contrast', 'attenuation' or 'tissue', got {self.refine_volume!r}")
        merged = {**REFINE_DEFAULTS, **dict(self.refine_options or {})}
        check_refine_keywords("refine_options", merged)
        _check_psf(merged.get("psf_px", 0.0))  # fail before any CT work, with refine_pose's message
        if self.min_similarity is not None and not -1.0 <= float(self.min_similarity) <= 1.0:
            raise ValueError(f"min_similarity: expected None or a similarity in [-1, 1], got {self.min_similarity}")
        if int(self.hypotheses) < 1:
            raise ValueError(f"hypotheses: expected >= 1, got {self.hypotheses}")
        spins = tuple(float(a) for a in (self.spin_deg or ()))
        if not all(np.isfinite(spins)):
            raise ValueError(f"spin_deg: expected finite angles in degrees, got {self.spin_deg!r}")
        g = self.display_gamma
        if not (g is None or g == "auto" or (isinstance(g, (int, float)) and not isinstance(g, bool) and np.isfinite(g) and g > 0)):
            raise ValueError(f"display_gamma: expected 'auto', None or an exponent > 0, got {g!r}")
        v = self.context_voxel_mm
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ValueError(f"context_voxel_mm: expected None or a voxel size > 0 (mm), got {v!r}")
        f = self.finish
        if f is not None and not (isinstance(f, (int, np.integer)) and not isinstance(f, bool) and f >= 1):
            raise ValueError(f"finish: expected None or a number of hypotheses >= 1, got {f!r}")
        flex = tuple(self.others_flexion_deg or ())
        if not all(isinstance(d, (int, float)) and not isinstance(d, bool) and np.isfinite(d) and abs(d) <= 180.0 for d in flex):
            raise ValueError(f"others_flexion_deg: expected angles in [-180, 180] degrees, got {self.others_flexion_deg!r}")
        object.__setattr__(self, "others_flexion_deg", tuple(float(d) for d in flex))
        m = self.merge_mm
        if m is not None and not (isinstance(m, (int, float)) and not isinstance(m, bool) and np.isfinite(m) and m > 0):
            raise ValueError(f"merge_mm: expected None or a distance > 0 (mm), got {m!r}")
        if not (isinstance(self.min_in_view, (int, float)) and 0.0 <= float(self.min_in_view) <= 1.0):
            raise ValueError(f"min_in_view: expected a share in [0, 1], got {self.min_in_view!r}")
        if self.other_bones not in (None, "refine", "posture"):
            raise ValueError(f"other_bones: expected 'refine', 'posture' or None, got {self.other_bones!r}")
        set_ = lambda k, x: object.__setattr__(self, k, x)  # noqa: E731 (normalise the frozen fields once)
        set_("refine_options", merged)
        set_("spin_deg", spins)
        set_("hypotheses", int(self.hypotheses))
        set_("last_pass_options", dict(self.last_pass_options or {}))
        set_("min_similarity", None if self.min_similarity is None else float(self.min_similarity))


_STAGES = (MatchOptions, SolveOptions, ScheduleOptions)


def split_options(match: MatchOptions | None, solve: SolveOptions | None, schedule: ScheduleOptions | None,
                  keywords: Mapping[str, Any]) -> tuple[MatchOptions, SolveOptions, ScheduleOptions]:
    """The three stages' options: the given dataclasses (or defaults) with ``keywords``
    (fields of any of them) laid over; an unknown keyword is a TypeError naming the valid ones."""
    given = [match or MatchOptions(), solve or SolveOptions(), schedule or ScheduleOptions()]
    names = [{f.name for f in dataclasses.fields(c)} for c in _STAGES]
    unknown = set(keywords) - set().union(*names)
    if unknown:
        raise TypeError(f"Registrar: unknown option(s) {sorted(unknown)}; valid: {sorted(set().union(*names))}")
    out = []
    for opts, fields in zip(given, names):
        kw = {k: v for k, v in keywords.items() if k in fields}
        out.append(dataclasses.replace(opts, **kw) if kw else opts)
    return out[0], out[1], out[2]
