"""The whole knee in one call: every bone the label map holds, and the joint angles.

Each bone with a model (femur, tibia, patella) is registered on its own, init-free --
global solve, refinement, verification -- so a radiograph whose knee is flexed away
from the CT's posture is the normal case, not a special one. The fibula is not registered:
it moves with the tibia (the proximal tibiofibular joint barely moves), so it takes the
tibia's pose and verdict. A joint pass then refines each bone once more (the finest
pyramid level) with every other bone rendered at its registered pose (instead of each
registration's own estimate of where the others are), kept only where it raises the
image similarity, and the bone is verified again. With ``place_registered`` the bones
verified before a bone (the femur first) are rendered at their poses already while it
is registered. Joint angles follow
:mod:`kneereg.joints` on the frames of :mod:`kneereg.anatomy`.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np

from .anatomy import anatomical_frames, group_flexion, knee_side
from .data.bone import BONES
from .geometry import Pose, Projector
from .io.ct import CT
from .joints import JointAngles, joint_angles
from .register import PreparedCT, Registrar, Registration, default_model_path, shipped_models

__all__ = ["KneeOptions", "BoneResult", "KneeRegistration", "KneeRegistrar", "knee_joints", "knee_document", "csv_row", "read_angles_csv", "ANGLE_FIELDS", "FOLLOWERS", "JOINTS"]

FOLLOWERS: dict[str, str] = {"fibula": "tibia"}  # bone -> the bone whose pose it takes
JOINTS: dict[str, tuple[str, str]] = {"tibiofemoral": ("femur", "tibia"), "patellofemoral": ("femur", "patella")}
CONVENTIONS = (
    "Grood & Suntay (1983) joint coordinate system (kneereg.joints): e1 = the femur's medio-lateral axis, "
    "e3 = the distal bone's long axis, e2 = e3 x e1; flexion about e1 (+ = knee bends), valgus = 90 deg - angle(e1, e3) "
    "(+ = valgus), external rotation about e3 (+ = anterior axis turns lateral); translations of the distal origin along "
    "e1 (lateral_mm), e2 (anterior_mm), -e3 (distraction_mm). Left knees are mirrored first, so signs mean the same on "
    "both sides. Frames (kneereg.anatomy): {frames}."
)


@dataclass(frozen=True)
class KneeOptions:
    """What :class:`KneeRegistrar` registers and how.

    bones: the bones to register (default: every bone the label map holds that has a
        model, plus the fibula as a follower of the tibia).
    joint_pass: refine each bone again with all the others at their registered poses.
    flexion_starts_deg: once the femur is registered, the tibia (and, by
        ``PATELLA_RATIO`` of each angle, the patella) is also refined from the CT's
        posture flexed by these angles about the femur's flexion axis -- hypotheses
        beside its own global solve's, competing by image similarity (a knee flexes
        mostly about that axis; one refinement's capture range is ~20-40 deg). ``()``
        keeps every bone init-free on its own.
    place_registered: each bone is registered with the bones verified before it (the
        femur first) rendered at their registered poses in every refinement pass
        (``Registrar.register(placed=)``), instead of placing them by its own
        refinement from the CT's posture -- which a knee flexed away from the CT puts
        far off, most harmfully for the patella, which the femur overlaps.
    joint_pass_restarts_deg: ``{bone: angle}``: the joint pass restarts the bone's
        finest level from its pose turned by +-angle about each axis and keeps the best
        similarity (``refine_pose(restarts_deg=)``): on a small bone LM stops on the
        similarity's ripples short of its optimum, which the patellofemoral angles show;
        for the femur the restarts cost far more time than they gain (docs/knee.md).
    tissue_with: bones whose soft-tissue context moves with another (verified) bone
        rather than their own (``Registrar.register(tissue_with=)``): the patella sits
        inside the thigh's tissue, and a context turning with the patella as the knee
        flexes outweighs the small bone in the image similarity.
    """

    bones: tuple[str, ...] | None = None
    joint_pass: bool = True
    flexion_starts_deg: tuple[float, ...] = (-25.0, 0.0, 25.0, 50.0, 75.0)
    place_registered: bool = True
    joint_pass_restarts_deg: Mapping[str, float] = field(default_factory=lambda: {"patella": 1.5})
    tissue_with: Mapping[str, str] = field(default_factory=lambda: {"patella": "femur"})

    def __post_init__(self) -> None:
        for bone, deg in self.joint_pass_restarts_deg.items():
            if bone not in BONES or not (isinstance(deg, (int, float)) and 0.0 <= deg <= 30.0):
                raise ValueError(f"joint_pass_restarts_deg[{bone!r}] = {deg!r}: expected a bone of {sorted(BONES)} and an angle in [0, 30] degrees")


@dataclass
class BoneResult:
    """One bone of a knee registration. ``follows`` names the bone whose pose it took."""

    registration: Registration | None
    world_to_camera: np.ndarray | None  # (4, 4) CT world mm -> first camera
    follows: str | None = None

    @property
    def success(self) -> bool:
        return bool(self.registration is not None and self.registration.success)


@dataclass
class KneeRegistration:
    """Every bone's pose, the joint angles between them, and how they were obtained."""

    bones: dict[str, BoneResult]
    joints: dict[str, JointAngles | None]
    side: Literal["left", "right"]
    frames: dict[str, np.ndarray]  # bone -> (4, 4) anatomical frame -> CT world
    frame_source: str  # "landmarks" or "automatic"
    timings_ms: dict[str, float] = field(default_factory=dict)
    joint_reasons: dict[str, str] = field(default_factory=dict)


class KneeRegistrar:
    """Register all bones of a knee CT to one or two radiographs (module docstring).

    Args:
        models: ``{bone: model path}``; default the shipped model of each bone.
        options: :class:`KneeOptions`.
        registrar_options: keyword arguments for every bone's :class:`Registrar`
            (``refine=True`` unless given: only refined poses verify, and joint angles
            are computed only between verified bones).
    """

    def __init__(self, models: Mapping[str, str | os.PathLike] | None = None, options: KneeOptions = KneeOptions(), **registrar_options: Any) -> None:
        self.options = options
        self.registrar_options = {"refine": True, **registrar_options}
        self.models = dict(models or {})
        self._registrars: dict[str, Registrar] = {}

    def registrar(self, bone: str) -> Registrar:
        """The (cached) single-bone registrar of ``bone``."""
        if bone not in self._registrars:
            path = self.models.get(bone) or default_model_path(bone)
            self._registrars[bone] = Registrar(path, **self.registrar_options)
        return self._registrars[bone]

    def _bones(self, ct: CT, values: Mapping[str, int]) -> list[str]:
        assert ct.labels is not None
        present = [b for b in values if b in BONES and np.any(ct.labels == values[b])]
        if self.options.bones is not None:
            missing = [b for b in self.options.bones if b not in present]
            if missing:
                raise ValueError(f"bones {missing}: not in the label map (it holds {present})")
            return list(self.options.bones)
        shipped = [b for b in present if b not in FOLLOWERS and (b in self.models or b in shipped_models())]
        return shipped + [b for b in present if FOLLOWERS.get(b) in shipped]

    def register(
        self,
        ct: CT,
        images: Sequence[np.ndarray],
        projectors: Sequence[Projector],
        view_poses: Sequence[np.ndarray] | None = None,
        label_values: Mapping[str, int] | None = None,
        landmarks: Mapping[str, np.ndarray] | None = None,
        side: Literal["left", "right"] | None = None,
        known: Mapping[str, np.ndarray] | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> KneeRegistration:
        """Register every bone of ``ct`` (with its label map) to the radiographs.

        ``known``: bones whose pose is already known, ``{bone: (4, 4) CT world -> first
        camera}`` (e.g. the femur from another source): not registered, reported as
        given, and placed for the others as a verified bone is. ``progress``: called with
        a line of text as each bone starts and ends (a call takes minutes).
        """
        say = progress or (lambda _: None)
        if ct.labels is None:
            raise ValueError(f"{ct.source}: the knee registration needs the CT's label map")
        values = dict(label_values or BONES)
        bones = self._bones(ct, values)
        given = _known_poses(known, bones)
        if not bones:
            raise ValueError(f"{ct.source}: no bone with a model in the label map (values {values}); models ship for {shipped_models()}")
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        prepared: dict[str, PreparedCT] = {}
        results: dict[str, BoneResult] = {}
        rel = [np.eye(4)] + [Pose.from_matrix(v).matrix for v in (view_poses or [])]
        side = side or knee_side(ct.labels, ct.affine, values, landmarks)
        frames = anatomical_frames(ct.labels, ct.affine, values, side, landmarks)
        for bone, m in given.items():
            pose_ct = Pose.from_matrix(m @ ct.bone_to_world)
            results[bone] = BoneResult(Registration(True, "given: the caller's known pose", None, pose_ct, None, None, None, [], [], {}), m)
        todo = [b for b in bones if b not in FOLLOWERS and b not in given]
        for i, bone in enumerate(todo):
            t = time.perf_counter()
            reg = self.registrar(bone)
            prepared[bone] = reg.prepare_arrays(ct.hu, ct.labels, ct.spacing, ct.origin, bone, label_values=values)
            starts = self._flexion_starts(bone, results.get("femur"), frames, ct, prepared[bone])
            placed = {b: r.registration.pose_ct for b, r in results.items()
                      if self.options.place_registered and r.success and r.registration is not None and r.registration.pose_ct is not None}
            say(f"[{i + 1}/{len(todo)}] {bone}: registering" + (f" beside the {', '.join(placed)}" if placed else "") + " ...")
            carrier = self.options.tissue_with.get(bone)
            out = reg.register(list(images), list(projectors), prepared[bone], view_poses=view_poses, starts=starts, placed=placed,
                               tissue_with=carrier if carrier in placed else None,
                               progress=None if progress is None else (lambda line: say(f"  {line}")))
            results[bone] = BoneResult(out, out.pose_world(ct.bone_to_world))
            timings[f"{bone}_ms"] = (time.perf_counter() - t) * 1e3
            p_txt = "" if out.p_success is None else f", p_success {out.p_success:.2f}"
            say(f"[{i + 1}/{len(todo)}] {bone}: {'verified' if out.success else 'not verified'}{p_txt} ({timings[f'{bone}_ms'] / 1e3:.0f} s)")
        if self.options.joint_pass and len(prepared) > 1:
            say(f"joint pass: each of {', '.join(prepared)} refined with the others at their poses ...")
            t = time.perf_counter()
            for bone in prepared:
                self._joint_pass(bone, results, prepared, list(images), list(projectors), rel)
                r = results[bone].registration
                assert r is not None
                results[bone].world_to_camera = r.pose_world(ct.bone_to_world)
            timings["joint_pass_ms"] = (time.perf_counter() - t) * 1e3
        for bone in bones:
            lead = FOLLOWERS.get(bone)
            if lead is not None and bone not in given:
                src = results.get(lead)
                results[bone] = BoneResult(src.registration if src else None, None if src is None else src.world_to_camera, follows=lead)
        joints, reasons = knee_joints(results, frames, side)
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return KneeRegistration(results, joints, side, frames, "landmarks" if landmarks else "automatic", timings, reasons)

    def _flexion_starts(self, bone: str, femur: BoneResult | None, frames: Mapping[str, np.ndarray], ct: CT, prepared: PreparedCT) -> list[Pose]:
        """``bone``'s starts from the femur's registered pose (``KneeOptions.flexion_starts_deg``),
        in its prepared frame: the CT's posture relative to the femur, flexed. The femur
        need not be verified (its verification is strict on flexed knees): the starts only
        compete with the bone's own hypotheses by image similarity."""
        if bone not in ("tibia", "patella") or femur is None or femur.world_to_camera is None or "femur" not in frames:
            return []
        to_ct = ct.bone_to_world @ prepared.bone.bone_to_ct()
        return [Pose.from_matrix(femur.world_to_camera @ group_flexion(frames["femur"], "femur", bone, d) @ to_ct) for d in self.options.flexion_starts_deg]

    def _joint_pass(self, bone: str, results: dict[str, BoneResult], prepared: dict[str, PreparedCT], images: list[np.ndarray],
                    projectors: list[Projector], rel: list[np.ndarray]) -> None:
        """Refine ``bone`` once more with every other bone group at its registered pose;
        keep it only if the similarity rises, then verify again (in place). It runs only
        with verified bones placed beside it, so it verifies with the bone's knee
        calibration (the one fitted beside a placed femur) where one ships, also for a
        bone first registered alone (the femur verified only in its own joint pass)."""
        from .verify import side_refused, verify

        out = results[bone].registration
        reg = self._registrars[bone]
        ct = prepared[bone]
        if out is None or out.pose is None or out.p_success is None or not out.refinement or reg.schedule_options.refine_volume != "tissue":
            return
        if side_refused(out.verification or {}):  # the CT's mirror fit as well: no polish makes it the right side
            return
        placed_by_own = (out.refinement.get("other_bones") or {})
        fixed, from_others = [], 0
        for name, vol in ct.others:
            lead = next((b for b in name.split("+") if b in results), None)
            lead_reg = None if lead is None else results[lead].registration
            if lead_reg is not None and lead_reg.pose_ct is not None and lead_reg.success:
                fixed.append((vol, Pose.from_matrix(lead_reg.pose_ct.matrix @ ct.bone.bone_to_ct())))
                from_others += 1
            elif name in placed_by_own:  # no trusted pose of its own: where this bone's registration put it
                fixed.append((vol, Pose.from_matrix(out.pose.matrix @ np.asarray(placed_by_own[name]["pose_from_posture"]))))
            else:
                fixed.append((vol, out.pose))
        if not from_others:
            return
        carrier = results.get(self.options.tissue_with.get(bone, ""))
        tissue = carrier.registration.pose_ct if carrier is not None and carrier.success and carrier.registration is not None else None
        reg.polish(out, images, projectors, ct, rel, fixed, report_as="joint_pass", tissue_with=tissue,
                   options={"restarts_deg": float(self.options.joint_pass_restarts_deg.get(bone, 0.0))})
        out.success = True  # the consensus stood (p_success was computed); verify decides again
        calibration = reg.placed_calibration or reg.calibration
        verify(out, projectors, ct, rel, reg.solve_options.threshold_px, calibration, reg.verify_options, bone_only=False)


def _known_poses(known: Mapping[str, np.ndarray] | None, bones: Sequence[str]) -> dict[str, np.ndarray]:
    """``known`` checked: bones of this registration, each a finite rigid (4, 4) matrix."""
    out: dict[str, np.ndarray] = {}
    for bone, m in (known or {}).items():
        if bone not in bones:
            raise ValueError(f"known[{bone!r}]: not a bone of this registration (expected one of {list(bones)})")
        a = np.asarray(m, dtype=np.float64)
        if a.shape != (4, 4) or not np.all(np.isfinite(a)):
            raise ValueError(f"known[{bone!r}]: expected a finite (4, 4) CT world -> camera matrix, got shape {a.shape}")
        Pose.from_matrix(a)  # raises on a matrix that is not a rigid motion
        out[bone] = a
    return out


def knee_joints(bones: Mapping[str, BoneResult], frames: Mapping[str, np.ndarray], side: Literal["left", "right"]) -> tuple[dict[str, JointAngles | None], dict[str, str]]:
    """The joint coordinates of :data:`JOINTS` whose two bones were registered (None,
    with a reason, where either is not verified), from their poses and frames."""
    joints: dict[str, JointAngles | None] = {}
    reasons: dict[str, str] = {}
    for name, (a, b) in JOINTS.items():
        ra, rb = bones.get(a), bones.get(b)
        if ra is None or rb is None or a not in frames or b not in frames:
            continue
        if ra.world_to_camera is None or rb.world_to_camera is None or not (ra.success and rb.success):
            joints[name] = None
            reasons[name] = f"not computed: the {a if not ra.success else b} is not verified"
            continue
        joints[name] = joint_angles(ra.world_to_camera @ frames[a], rb.world_to_camera @ frames[b], side)
    return joints, reasons


def knee_document(knee: KneeRegistration, ct: CT, registrars: Mapping[str, Registrar]) -> dict[str, Any]:
    """The knee registration as the JSON document ``kneereg register --bone all`` writes
    (docs/knee.md): per-bone matrices (CT world -> first camera) and verdicts, joint
    angles, the knee's side and the frames used."""
    bones: dict[str, Any] = {}
    for name, r in knee.bones.items():
        reg = r.registration
        entry: dict[str, Any] = {"success": r.success, "reason": None if reg is None else reg.reason,
                                 "p_success": None if reg is None else reg.p_success}
        if r.follows:
            entry["follows"] = r.follows
            entry["reason"] = f"moves with the {r.follows} (no {name} model): {entry['reason']}"
        if r.world_to_camera is not None:
            entry["matrix" if r.success else "unverified_matrix"] = np.asarray(r.world_to_camera).tolist()
        if reg is not None and not r.follows:
            entry.update({
                "std_rotation_deg": None if reg.std_rotation_deg is None else np.asarray(reg.std_rotation_deg).tolist(),
                "std_translation_mm": None if reg.std_translation_mm is None else np.asarray(reg.std_translation_mm).tolist(),
                "std_source": reg.std_source,
                "verification": reg.verification,
                "model_id": registrars[name].model_id if name in registrars else None,
                "timings_ms": reg.timings_ms,
                "joint_pass": None if not reg.refinement else (reg.refinement.get("joint_pass") or {}).get("applied"),
            })
        bones[name] = entry
    joints = {name: (None if j is None else j.as_dict()) for name, j in knee.joints.items()}
    frames_txt = ("from the landmarks file (epicondyles, tibial plateau points, patella centre) and each bone's long axis"
                  if knee.frame_source == "landmarks" else
                  "automatic (kneereg.anatomy): long axis = principal axis of the bone's voxels, x = the patient's right made orthogonal")
    return {
        "frame": "CT world (mm, NIfTI/DICOM affine as nibabel reports it) -> camera of the first radiograph; Xc = R Xw + t",
        "ct": ct.source,
        "side": knee.side,
        "bones": bones,
        "joints": joints,
        "joint_reasons": knee.joint_reasons,
        "anatomical_frames": {k: v.tolist() for k, v in knee.frames.items()},
        "conventions": CONVENTIONS.format(frames=frames_txt),
        "timings_ms": knee.timings_ms,
    }


# the CSV row ``--csv`` appends: one per registration
CSV_FIELDS: tuple[str, ...] = (
    "radiographs", "side",
    *[f"{b}_{k}" for b in ("femur", "tibia", "fibula", "patella") for k in ("success", "p_success")],
    *[f"{j}_{k}" for j in JOINTS for k in JointAngles.__dataclass_fields__],
    "total_ms",
)


def csv_row(knee: KneeRegistration, radiographs: Sequence[str]) -> dict[str, Any]:
    """One CSV row of :data:`CSV_FIELDS` (empty where a bone or joint is absent)."""
    row: dict[str, Any] = {"radiographs": ";".join(radiographs), "side": knee.side, "total_ms": round(knee.timings_ms.get("total_ms", 0.0), 1)}
    for b, r in knee.bones.items():
        row[f"{b}_success"] = int(r.success)
        p = None if r.registration is None else r.registration.p_success
        row[f"{b}_p_success"] = "" if p is None else round(p, 4)
    for j, a in knee.joints.items():
        for k, v in ({} if a is None else a.as_dict()).items():
            row[f"{j}_{k}"] = round(v, 4)
    return {k: row.get(k, "") for k in CSV_FIELDS}


# the joint angles a session CSV holds per joint, in the order figures show them
ANGLE_FIELDS: tuple[str, ...] = ("flexion_deg", "valgus_deg", "external_rotation_deg")


def read_angles_csv(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """The joint angles of a ``--csv`` session file, one array per joint and angle of
    :data:`ANGLE_FIELDS` over its rows (NaN where the joint was not reported: a bone
    not verified). Raises ValueError when the file has no joint-angle columns."""
    import csv

    p = Path(path)
    with p.open(newline="") as f:
        rows = list(csv.DictReader(f))
    fields = set(rows[0]) if rows else set()
    joints = [j for j in JOINTS if all(f"{j}_{k}" in fields for k in ANGLE_FIELDS)]
    if not joints:
        want = ", ".join(f"{j}_{k}" for j in JOINTS for k in ANGLE_FIELDS[:1])
        raise ValueError(f"{p}: expected a kneereg register --bone all --csv file with joint-angle columns ({want}, ...), "
                         f"got {'no rows' if not rows else 'columns ' + ', '.join(sorted(fields)[:6])}")

    def value(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else float("nan")
        except ValueError:
            raise ValueError(f"{p}: expected a number or an empty field for a joint angle, got {text!r}") from None

    return {j: {k: np.array([value(r.get(f"{j}_{k}")) for r in rows]) for k in ANGLE_FIELDS} for j in joints}
