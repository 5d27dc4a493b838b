"""Verification: how likely a registration is right, and honest intervals around it.

Every registration (global or refined, one or several views) is scored from what it
already has -- no new renders beyond one bone silhouette per view:

* ``inlier_share`` / ``min_view_inlier_share``: matches the *final* pose explains
  (within the RANSAC threshold), over all views / in its worst view;
* ``silhouette_iou``: the model's predicted bone pixels (confidence > 0.5) against
  the bone's silhouette at the pose (a wrong bone, patient or side, or noise,
  disagrees);
* ``feature_agreement``: mean cosine between each CT point's feature and the pixel
  feature where the pose projects it;
* ``similarity``: the refinement's image similarity at the pose (0 when not refined);
* ``hypothesis_gap`` / ``runner_up_mm``: the similarity margin to, and the distance
  from, the best other hypothesis more than 5 mm away (refined, several hypotheses;
  the chosen one is never its own runner-up, however far its last passes moved it);
* ``log_depth_sd``: the PnP covariance's depth spread (single-view depth is weak);
* indicators ``refined``, ``two_views`` and ``bone_only`` (the images are bone-only
  DRRs: ``refine_volume="attenuation"``), and ``similarity_bone_only`` (the
  similarity of a bone-only DRR registration, which reaches ~1 at the truth while a
  radiograph's stays far lower).

A logistic model over these (fitted by ``examples/calibrate_verification.py`` on
calibration knees that are neither training nor evaluation knees, stored in
``assets/verification.json``) gives ``p_success`` = P(mTRE < 5 mm); ``success`` is
``p_success >= min_p`` in a setting where the calibration accepted at least
:data:`MIN_SUPPORT` registrations (fewer cannot vouch for a pose). A calibration fitted
on some settings only (``meta["fitted_on"]``: the refined ones, where the logistic
model then spends its weights) reports no p for the others. The same file rescales the reported standard deviations per
setting and image kind (:func:`std_groups`) so that their 95% intervals cover 95% of
calibration errors.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from .geometry import Pose, Projector
from .metrics import mean_point_distance_mm, reprojection_errors

if TYPE_CHECKING:
    from .register import PreparedCT, Registration

__all__ = ["FEATURES", "Z_CLIP", "standardised", "Calibration", "VerifyOptions", "calibration_for", "default_calibration", "verification_features", "verify", "setting_of", "std_groups",
           "refined_similarity", "check_side", "side_refused", "SIDE_KEYS"]

FEATURES = (
    "inlier_share",
    "min_view_inlier_share",
    "silhouette_iou",
    "feature_agreement",
    "similarity",
    "hypothesis_gap",
    "runner_up_mm",
    "log_depth_sd",
    "refined",
    "two_views",
    "bone_only",
    "similarity_bone_only",
)
SIDE_KEYS = ("side_similarity", "mirror_similarity", "side_ok")  # what the side check (check_side) adds to ``verification``
CALIBRATION_DIR = Path(__file__).parent / "assets" / "verification"
CALIBRATION_FORMAT = "kneereg-verification/1"
DISTINCT_MM = 5.0  # hypotheses farther apart than this count as different answers
_NO_RUNNER_UP_MM = 0.0
_NO_GAP = 0.2  # gap recorded when no distinct runner-up exists (a clear win)


@dataclass(frozen=True)
class VerifyOptions:
    """Operating point: ``success`` when ``p_success >= min_p`` (default chosen for precision)."""

    min_p: float | None = None  # None: the calibration's own threshold
    silhouette_threshold: float = 1e-3  # bone line integral above which a pixel is in the silhouette
    require_calibration: bool = False  # no calibration for the model: success=false (nothing vouches for the pose)
    check_side: bool = False  # also register the CT mirrored left-right; success=false where the mirror fits as well (check_side)
    merge_mm: float | None = None  # the registrar's ScheduleOptions.merge_mm: a calibration vouches only for hypotheses finished as its rows'

    def __post_init__(self) -> None:
        if self.min_p is not None and not 0.0 <= self.min_p <= 1.0:
            raise ValueError(f"min_p must be in [0, 1], got {self.min_p!r}")


MIN_SUPPORT = 5  # a setting whose calibration accepted fewer registrations than this vouches for none
# standardised features are clipped to +-Z_CLIP before the logistic model weighs them: a
# feature far outside every calibration row (e.g. one the calibration never saw vary)
# must not buy a confident p by extrapolation (docs/verification.md)
Z_CLIP = 4.0


def standardised(x: np.ndarray, mean: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(x - mean) / scale``, clipped to +-:data:`Z_CLIP` (the fit's and the score's)."""
    return np.clip((np.asarray(x, dtype=np.float64) - mean) / scale, -Z_CLIP, Z_CLIP)


def _others_flexion(reg: "Registration", calibration: Calibration) -> str | None:
    """Why the calibration cannot vouch for where the other bones started (the rows'
    ``others_flexion_deg`` differ from this registration's), or None when they agree."""
    ref = reg.refinement or {}
    if ref.get("others_start") not in ("posture", "flexion"):  # nothing placed, or a tracked frame's carried placements
        return None
    used = tuple(float(d) for d in ref.get("others_flexion_deg", ()))
    fitted = tuple(float(d) for d in calibration.meta.get("others_flexion_deg", ()))
    if used == fitted:
        return None
    return (f"unverified: this calibration was fitted on registrations whose other bones started at flexion {list(fitted) or 'posture only'}, "
            f"this one's at {list(used) or 'posture only'}: its similarity is not the one the calibration saw (leave others_flexion_deg at the calibration's)")


def setting_of(refined: bool, views: int) -> str:
    """The calibration group of a registration: 'global-1', 'refined-2', ..."""
    return f"{'refined' if refined else 'global'}-{min(int(views), 2)}"


def std_groups(setting: str, bone_only: bool) -> tuple[str, str]:
    """The interval tables' keys for a registration, most specific first: the setting
    and the image kind ('refined-2 drr' / 'refined-2 radiograph': a radiograph's errors
    are wider than a bone-only DRR's), then the setting alone (calibrations fitted
    before the split hold only that)."""
    return f"{setting} {'drr' if bone_only else 'radiograph'}", setting


def _lookup(table: dict[str, list[float]], keys: Sequence[str]) -> tuple[str, list[float]] | None:
    return next(((k, table[k]) for k in keys if k in table), None)


@dataclass
class Calibration:
    """A fitted verification model (see the module docstring)."""

    mean: np.ndarray  # (F,) feature standardisation
    scale: np.ndarray  # (F,)
    coef: np.ndarray  # (F,) logistic weights on standardised features
    intercept: float
    threshold: float  # default min_p
    std_scale: dict[str, list[float]] = field(default_factory=dict)  # setting -> (x, y, z, rotation) factors on the raw std
    std_default: dict[str, list[float]] = field(default_factory=dict)  # setting -> (x, y, z, rotation) when no raw std exists
    meta: dict[str, Any] = field(default_factory=dict)
    std_floor: dict[str, list[float]] = field(default_factory=dict)  # setting -> (x, y, z, rotation) added in quadrature to the scaled std
    support: dict[str, int] = field(default_factory=dict)  # setting -> calibration registrations accepted at the threshold (empty: not recorded)

    def vouches(self, setting: str) -> bool:
        """Whether the calibration accepted enough registrations of ``setting``
        (:data:`MIN_SUPPORT`) to vouch for one (always, for a file without the counts),
        and ``setting`` is among its ``meta["vouches_for"]`` where that is given."""
        if not self.covers(setting):
            return False
        return not self.support or self.support.get(setting, 0) >= MIN_SUPPORT

    def scores(self, setting: str) -> bool:
        """Whether the logistic model was fitted on registrations of ``setting``
        (``meta["fitted_on"]``; all when not given): outside them p would be an
        extrapolation, so none is reported."""
        only = self.meta.get("fitted_on")
        return only is None or setting in only

    def covers(self, setting: str) -> bool:
        """Whether ``setting`` is among the settings the calibration was fitted to vouch
        for (``meta["vouches_for"]``; all when not given) and scores (:meth:`scores`)."""
        only = self.meta.get("vouches_for")
        return self.scores(setting) and (only is None or setting in only)

    def scaled_sd(self, keys: Sequence[str], raw: np.ndarray) -> tuple[str, np.ndarray] | None:
        """(key, (4,) SDs) for raw SDs (x, y, z, rotation norm): ``sqrt((k raw)^2 + f^2)``
        with the first of ``keys`` the tables hold; None when none does."""
        hit = _lookup(self.std_scale, keys)
        if hit is None:
            return None
        f = np.asarray(self.std_floor.get(hit[0], [0.0] * 4), float)
        return hit[0], np.hypot(np.asarray(raw, float) * np.asarray(hit[1], float), f)

    def logit(self, x: np.ndarray) -> np.ndarray:
        return standardised(x, self.mean, self.scale) @ self.coef + self.intercept

    def p_success(self, x: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.clip(self.logit(x), -40, 40)))

    def contributions(self, x: np.ndarray) -> dict[str, float]:
        """Each feature's share of the logit relative to an average calibration case."""
        z = standardised(x, self.mean, self.scale)
        return {f: float(c) for f, c in zip(FEATURES, z * self.coef)}

    def to_dict(self) -> dict[str, Any]:
        if self.meta.get("features", list(FEATURES)) != list(FEATURES):
            raise ValueError(f"this calibration was fitted on other features ({self.meta['features']}) than kneereg's {list(FEATURES)}: an experiment, not a file to load")
        return {
            "format": CALIBRATION_FORMAT,
            "features": list(FEATURES),
            "mean": self.mean.tolist(),
            "scale": self.scale.tolist(),
            "coef": self.coef.tolist(),
            "intercept": float(self.intercept),
            "threshold": float(self.threshold),
            "std_scale": self.std_scale,
            "std_default": self.std_default,
            "std_floor": self.std_floor,
            "support": self.support,
            "meta": self.meta,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Calibration":
        if d.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"not a kneereg verification calibration (format {d.get('format')!r}, expected {CALIBRATION_FORMAT!r})")
        if list(d["features"]) != list(FEATURES):
            raise ValueError(f"calibration features {d['features']} differ from this kneereg's {list(FEATURES)}: recalibrate")
        return cls(
            np.asarray(d["mean"], float), np.asarray(d["scale"], float), np.asarray(d["coef"], float), float(d["intercept"]),
            float(d["threshold"]), dict(d.get("std_scale", {})), dict(d.get("std_default", {})), dict(d.get("meta", {})),
            dict(d.get("std_floor", {})), {k: int(v) for k, v in d.get("support", {}).items()},
        )

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        return cls.from_dict(json.loads(Path(path).read_text()))


def default_calibration(bone: str) -> Calibration | None:
    """The shipped calibration of ``bone``'s shipped model, or None when there is none."""
    path = CALIBRATION_DIR / f"{bone}.json"
    return Calibration.load(path) if path.is_file() else None


def calibration_for(spec: str | Path | None, bone: str, model_id: str) -> Calibration | None:
    """The calibration a registrar uses: ``"auto"`` -- the shipped one when it was fitted
    for this very model (``meta.model_id``), else none; a path -- that file (its model
    must match too); None -- none (``p_success`` stays None, ``success`` keeps the
    consensus rules)."""
    if spec is None:
        return None
    if isinstance(spec, str) and spec == "auto":
        try:
            cal = default_calibration(bone)
        except ValueError as e:  # a calibration of another kneereg version: unusable, not fatal
            warnings.warn(f"shipped verification calibration for {bone} ignored: {e}", stacklevel=2)
            return None
        return cal if cal is not None and cal.meta.get("model_id") == model_id else None
    cal = Calibration.load(spec)
    if cal.meta.get("model_id") not in (None, model_id):
        raise ValueError(f"verification calibration {spec} was fitted for model {cal.meta.get('model_id')}, not this registrar's {model_id}")
    return cal


def refined_similarity(reg: "Registration") -> float:
    """The image similarity at ``reg``'s pose from its last refinement pass (0 when not refined)."""
    ref = reg.refinement or {}
    last = ref.get("linearized") or ref
    sim = last.get("similarity_after") if last.get("applied") else last.get("similarity_before")
    return float(sim) if sim is not None and np.isfinite(sim) else 0.0


def verification_features(
    reg: "Registration",
    projectors: Sequence[Projector],
    ct: "PreparedCT",
    rel: Sequence[np.ndarray],
    threshold_px: float,
    options: VerifyOptions = VerifyOptions(),
    bone_only: bool = False,
) -> dict[str, float]:
    """The score's components for ``reg`` (module docstring); needs ``reg.pose``.
    ``bone_only``: the images are bone-only DRRs (not radiographs)."""
    from .drr import render_drr

    if reg.pose is None:
        raise ValueError("verification_features: the registration has no pose")
    shares, ious, agree = [], [], []
    n_in = n_all = 0
    feats = ct.features / np.maximum(np.linalg.norm(ct.features, axis=1, keepdims=True), 1e-12)
    for v, (m, pr) in enumerate(zip(reg.matches, projectors)):
        pose_v = Pose.from_matrix(np.asarray(rel[v]) @ reg.pose.matrix)
        if len(m["uv"]):
            ok = reprojection_errors(m["uv"], m["points"], pose_v, pr) <= threshold_px
            shares.append(float(ok.mean()))
            n_in += int(ok.sum())
            n_all += len(ok)
        else:
            shares.append(0.0)
        sil = render_drr(ct.bone.volume, pose_v, pr) > options.silhouette_threshold
        fg = np.asarray(m["confidence"]) > 0.5
        union = float((sil | fg).sum())
        ious.append(float((sil & fg).sum()) / union if union else 0.0)
        xc = pose_v.apply(np.asarray(ct.points, dtype=np.float64))
        uv = (xc @ pr.K.T)[:, :2] / xc[:, 2:3]
        u, vv = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        h, w = pr.shape
        inside = (u >= 0) & (u < w) & (vv >= 0) & (vv < h) & (xc[:, 2] > 0)
        if inside.any():
            g = np.asarray(m["pixel_features"])[:, vv[inside], u[inside]].T  # (n, d)
            g = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
            agree.append(float((g * feats[inside]).sum(1).mean()))
        else:
            agree.append(-1.0)
    refined = bool(reg.refinement)
    sim = refined_similarity(reg)
    gap, runner = _NO_GAP, _NO_RUNNER_UP_MM
    if reg.hypotheses and reg.pose_ct is not None:
        pts = np.asarray(ct.points, dtype=np.float64) @ ct.bone.bone_to_ct()[:3, :3].T + ct.bone.bone_to_ct()[:3, 3]
        best_sim = max((h["similarity"] for h in reg.hypotheses if h["similarity"] is not None), default=None)
        others = [
            h for h in reg.hypotheses
            if not h.get("chosen") and h["pose_ct"] is not None and h["similarity"] is not None
            and mean_point_distance_mm(pts, np.asarray(h["pose_ct"]), reg.pose_ct.matrix) > DISTINCT_MM
        ]
        if others and best_sim is not None:
            top = max(others, key=lambda h: h["similarity"])
            gap = float(best_sim - top["similarity"])
            runner = mean_point_distance_mm(pts, np.asarray(top["pose_ct"]), reg.pose_ct.matrix)
    # the PnP's spread, also when verified again; none for a pose without a PnP solve,
    # whose reported SDs are the calibration's defaults, not a measurement
    sd = reg.std_pnp[0] if reg.std_pnp is not None else (None if reg.std_calibrated else reg.std_translation_mm)
    depth_sd = float(sd[2]) if sd is not None and np.isfinite(sd[2]) else 0.0
    return {
        "inlier_share": n_in / n_all if n_all else 0.0,
        "min_view_inlier_share": min(shares) if shares else 0.0,
        "silhouette_iou": float(np.mean(ious)) if ious else 0.0,
        "feature_agreement": float(np.mean(agree)) if agree else -1.0,
        "similarity": sim,
        "hypothesis_gap": float(np.clip(gap, -1.0, 1.0)),
        "runner_up_mm": float(min(runner, 200.0)),
        "log_depth_sd": math.log1p(depth_sd),
        "refined": float(refined),
        "two_views": float(len(reg.matches) > 1),
        "bone_only": float(bone_only),
        "similarity_bone_only": sim * float(bone_only),
    }


def _reason(feat: dict[str, float], contrib: dict[str, float], p: float) -> str:
    """A reason a person can act on, from the features that pulled the score down most."""
    if feat["silhouette_iou"] < 0.25:
        return (f"bone not found in the image: the model's bone pixels and the bone's silhouette at the pose overlap "
                f"{feat['silhouette_iou']:.0%} (wrong bone, patient or side, or no bone in view?)")
    if feat["runner_up_mm"] > DISTINCT_MM and feat["hypothesis_gap"] < 0.02:
        return (f"two hypotheses disagree by {feat['runner_up_mm']:.0f} mm with nearly equal image similarity "
                f"(gap {feat['hypothesis_gap']:.3f}): " + ("the views do not decide between them (check the overlay; the model's matches may be poor on this knee)"
                                                           if feat["two_views"] else "add a second view"))
    if feat["two_views"] and feat["min_view_inlier_share"] < 0.1:
        return (f"one view barely supports the pose: only {feat['min_view_inlier_share']:.0%} of its matches agree with the joint pose "
                "(the views' relative pose or the bone/side in that view may be wrong, or the model's matches there are poor, "
                "as on a strongly flexed knee: check the overlay)")
    if not feat["two_views"] and not feat["refined"]:
        return "depth undetermined from one view: the global solve's depth is unreliable; add a second view or --refine"
    if not feat["refined"]:
        return f"global solve not verified (p_success {p:.2f}): without refinement its pose is often tens of mm off; use --refine"
    worst = min(contrib, key=lambda k: contrib[k])
    return f"verification failed: p_success {p:.2f} (weakest evidence: {worst} = {feat[worst]:.3f})"


def verify(
    reg: "Registration",
    projectors: Sequence[Projector],
    ct: "PreparedCT",
    rel: Sequence[np.ndarray],
    threshold_px: float,
    calibration: Calibration | None,
    options: VerifyOptions = VerifyOptions(),
    bone_only: bool = False,
) -> None:
    """Score ``reg`` in place: ``verification`` (the components), ``p_success``,
    ``success``/``reason`` from the calibrated threshold, and calibrated ``std_*``.
    Without a calibration the components are recorded and, with
    ``options.require_calibration``, the pose is reported unverified."""
    if reg.pose is None or not reg.success:
        return
    feat = verification_features(reg, projectors, ct, rel, threshold_px, options, bone_only)
    # a side check's verdict (check_side, on the bone registered alone) stands through later passes
    reg.verification = {**feat, **{k: v for k, v in (reg.verification or {}).items() if k in SIDE_KEYS}}
    if calibration is None:
        if options.require_calibration:
            reg.success = False
            reg.reason = ("unverified: no verification calibration ships for this model, so nothing vouches for the pose "
                          "(fit one: examples/calibrate_verification.py; or verification=None to keep the consensus verdict)")
        return
    x = np.array([feat[f] for f in FEATURES])
    setting = setting_of(bool(feat["refined"]), len(reg.matches))
    p = float(calibration.p_success(x))
    reg.p_success = p if calibration.scores(setting) else None
    keys = std_groups(setting, bone_only)
    if reg.std_pnp is None and not reg.std_calibrated and reg.std_translation_mm is not None and reg.std_rotation_deg is not None:
        reg.std_pnp = (np.asarray(reg.std_translation_mm, float), np.asarray(reg.std_rotation_deg, float))  # kept: a second verify (the joint pass) scales these again
    raw_t, raw_r = reg.std_pnp if reg.std_pnp is not None else (None, None)  # (a default from an earlier verify is not raw)
    scale = None
    if raw_t is not None and raw_r is not None and np.all(np.isfinite(raw_t)) and np.all(np.isfinite(raw_r)):
        raw_r = np.asarray(raw_r, float)
        scale = calibration.scaled_sd(keys, np.append(np.asarray(raw_t, float), np.linalg.norm(raw_r)))
    default = _lookup(calibration.std_default, keys)
    if scale is not None:
        reg.std_translation_mm = scale[1][:3]
        # the rotation's factor is on the norm of the three axes' SDs: each axis keeps its share
        norm = float(np.linalg.norm(raw_r))
        reg.std_rotation_deg = raw_r * (scale[1][3] / norm) if norm > 0 else np.full(3, scale[1][3] / math.sqrt(3.0))
        reg.std_source = f"calibrated ({scale[0]})"
    elif default is not None:
        reg.std_translation_mm = np.asarray(default[1][:3], float)
        reg.std_rotation_deg = np.full(3, default[1][3] / math.sqrt(3.0))
        reg.std_source = f"calibrated ({default[0]})"
    # else: no calibration data for this setting -- the PnP spread stays, labelled "pnp"
    threshold = calibration.threshold if options.min_p is None else options.min_p
    if calibration.meta.get("side_checked") and not options.check_side:
        reg.success = False
        reg.reason = ("unverified: this calibration was fitted on side-checked registrations (the other knee's CT refused first), "
                      "so it vouches only for one: register with check_side=True (--check-side)")
    elif len(reg.hypotheses or ()) > 1 and calibration.meta.get("merge_mm") != options.merge_mm:
        reg.success = False
        reg.reason = (f"unverified: this calibration was fitted on registrations with merge_mm={calibration.meta.get('merge_mm')}, this one used "
                      f"merge_mm={options.merge_mm}: its hypothesis gap and runner-up are not those the calibration saw (leave merge_mm at the calibration's)")
    elif (why := _others_flexion(reg, calibration)) is not None:
        reg.success = False
        reg.reason = why
    elif not calibration.scores(setting):
        reg.success = False
        reg.reason = (f"unverified: this calibration scores {', '.join(calibration.meta['fitted_on'])} registrations only, "
                      f"not {setting}{' (a global pose is often tens of mm off): use --refine' if not feat['refined'] else ''}")
    elif p < threshold:
        reg.success = False
        reg.reason = _reason(feat, calibration.contributions(x), p)
    elif not calibration.covers(setting):
        reg.success = False
        reg.reason = (f"unverified: p_success {p:.2f}, but this calibration vouches only for {', '.join(calibration.meta['vouches_for'])} "
                      f"({calibration.meta.get('vouches_note', 'not fitted for this setting')}){'; add a second view' if len(reg.matches) < 2 else ''}")
    elif not calibration.vouches(setting):
        n = calibration.support.get(setting, 0)
        reg.success = False
        reg.reason = (f"unverified: p_success {p:.2f}, but the calibration accepted only {n} registration(s) of this setting ({setting}) -- "
                      f"too few to vouch for a pose{'; add a second view' if len(reg.matches) < 2 else ''}")


def check_side(reg: "Registration", mirror: "Registration", bone: str) -> None:
    """The side check (in place): ``mirror`` is the same images registered to the CT
    mirrored left-right (the other side's bone). A right pose fits its images better
    than its mirror does, while a CT of the wrong knee loses to its own mirror
    (measured: docs/verification.md), so ``reg`` fails where the mirror fits at least as
    well. Records :data:`SIDE_KEYS` in ``reg.verification``; needs refined registrations."""
    own = refined_similarity(reg)
    alt = refined_similarity(mirror) if mirror.pose is not None and mirror.refinement else -1.0  # no pose: the least similarity
    ok = own > alt
    reg.verification = {**(reg.verification or {}), **dict(zip(SIDE_KEYS, (own, alt, float(ok))))}
    if not ok and reg.success:
        reg.success = False
        reg.reason = (f"side check failed: the CT mirrored left-right (the other side's {bone}) fits the radiograph as well "
                      f"(image similarity {alt:.3f} against {own:.3f}): is the CT the other knee, or the radiograph flipped?")


def side_refused(record: Mapping[str, Any]) -> bool:
    """Whether a ``verification`` dict or a collected row says the side check refused
    the pose (``side_ok`` 0, as a number or CSV text); False where none ran."""
    v = record.get("side_ok")
    return v not in (None, "") and float(v) == 0.0
