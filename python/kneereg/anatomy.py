"""Anatomical frames of the knee bones in a CT, for the joint coordinate system.

Each frame is a rigid map bone frame -> CT world (mm) with the axes of
:mod:`kneereg.joints`: x = the patient's right, y = anterior, z = superior (the long
axis), so the same construction serves both knees. Two constructions:

* **automatic** (from the label map): z = the principal axis of the bone's voxels
  nearest world z, signed to point superior (world +z); x = world +x (RAS: the patient's right) made
  orthogonal to z; y = z x x. Origins: femur -- the centre of the box (along x and y)
  of its most distal 20 mm, at their mean height (between the condyles); tibia -- the
  same for its most proximal 20 mm (the plateau); patella -- its centroid. Needs a RAS-oriented CT (``kneereg.io.ct.load_ct`` reorients).
* **landmarks** (a ``landmarks.json`` as ``kneereg synth`` writes, world mm): the femur's
  x from the epicondyles and origin at their midpoint, the tibia's x from the plateau
  points and origin at their midpoint, the patella's origin at ``patella_center``; z
  stays the long axis (x is made orthogonal to it).

Which knee it is: from the landmarks (the medial epicondyle lies towards the patient's
right in a left knee), else from the fibula, which lies lateral to the tibia.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, Mapping, Sequence

import numpy as np

from .geometry import rotation_matrix

__all__ = ["anatomical_frames", "femur_frame_of", "flex", "flexion_moves", "group_flexion", "knee_side", "read_landmarks", "END_MM", "PATELLA_RATIO"]

END_MM = 20.0  # depth of the distal femur / proximal tibia slab whose centroid is the origin
PATELLA_RATIO = 2.0 / 3.0  # the patella turns by this share of the tibia's flexion (about 0.6-0.7 in vivo)


def read_landmarks(path: str | Path) -> dict[str, np.ndarray]:
    """Landmarks (world mm) from a JSON file: ``{"landmarks": {name: [x, y, z]}}`` or
    ``{name: [x, y, z]}`` (an entry may also be ``{"xyz": [...]}``)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except ValueError as e:
        raise ValueError(f"{p}: not JSON ({e})") from None
    table = doc.get("landmarks", doc) if isinstance(doc, dict) else None
    if not isinstance(table, dict):
        raise ValueError(f"{p}: expected {{\"landmarks\": {{name: [x, y, z]}}}}")
    out = {}
    for name, v in table.items():
        xyz = v.get("xyz") if isinstance(v, dict) else v
        a = np.asarray(xyz, dtype=np.float64)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{p}: landmark {name!r}: expected three finite numbers (mm), got {xyz!r}")
        out[name] = a
    return out


def _voxels_world(labels: np.ndarray, value: int, affine: np.ndarray) -> np.ndarray:
    idx = np.argwhere(labels == value)
    if len(idx) < 10:
        raise ValueError(f"label {value}: {len(idx)} voxels; expected a segmented bone")
    return idx @ affine[:3, :3].T + affine[:3, 3]


def _long_axis(points: np.ndarray) -> np.ndarray:
    """The principal axis nearest world z (superior), signed superior: the femur's and
    tibia's first axis; for the near-round patella the one that runs proximo-distally."""
    c = points - points.mean(0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
    z = vt[int(np.argmax(np.abs(vt[:, 2])))]
    return z if z[2] >= 0 else -z


def _end_centre(pts: np.ndarray, axes: np.ndarray, distal: bool) -> np.ndarray:
    """Centre of the box (frame x, y) of the bone's end slab, at the slab's mean height."""
    q = pts @ axes  # frame coordinates (x, y, z)
    slab = q[q[:, 2] <= q[:, 2].min() + END_MM] if distal else q[q[:, 2] >= q[:, 2].max() - END_MM]
    c = np.array([(slab[:, 0].min() + slab[:, 0].max()) / 2, (slab[:, 1].min() + slab[:, 1].max()) / 2, slab[:, 2].mean()])
    return axes @ c


def _frame(z: np.ndarray, x_hint: np.ndarray, origin: np.ndarray) -> np.ndarray:
    x = x_hint - (x_hint @ z) * z
    n = np.linalg.norm(x)
    if n < 1e-6:
        raise ValueError("the medio-lateral direction is parallel to the bone's long axis")
    x = x / n
    m = np.eye(4)
    m[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    m[:3, 3] = origin
    return m


def knee_side(labels: np.ndarray, affine: np.ndarray, values: Mapping[str, int], landmarks: Mapping[str, np.ndarray] | None = None) -> Literal["left", "right"]:
    """'left' or 'right' from the landmarks (epicondyles) or the fibula's side of the tibia."""
    if landmarks and "medial_epicondyle" in landmarks and "lateral_epicondyle" in landmarks:
        return "left" if landmarks["medial_epicondyle"][0] > landmarks["lateral_epicondyle"][0] else "right"
    if "fibula" not in values or "tibia" not in values or not np.any(labels == values["fibula"]):
        raise ValueError("knee side: no fibula in the label map and no epicondyle landmarks; pass the side explicitly")
    fib = _voxels_world(labels, values["fibula"], affine).mean(0)
    tib = _voxels_world(labels, values["tibia"], affine).mean(0)
    return "right" if fib[0] > tib[0] else "left"  # lateral = the patient's right in a right knee


def anatomical_frames(
    labels: np.ndarray,
    affine: np.ndarray,
    values: Mapping[str, int],
    side: Literal["left", "right"],
    landmarks: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """``{bone: (4, 4) anatomical frame -> world}`` for the femur, tibia and patella the
    label map holds (module docstring); ``values`` maps bone names to label values."""
    lm = dict(landmarks or {})
    right = np.array([1.0, 0.0, 0.0])
    sign = 1.0 if side == "right" else -1.0  # lateral - medial points to the patient's right in a right knee
    frames: dict[str, np.ndarray] = {}
    for bone in ("femur", "tibia", "patella"):
        if bone not in values or not np.any(labels == values[bone]):
            continue
        pts = _voxels_world(labels, values[bone], affine)
        z = _long_axis(pts)
        x_hint, origin = right, pts.mean(0)
        if bone in ("femur", "tibia"):
            origin = _end_centre(pts, _frame(z, right, np.zeros(3))[:3, :3], distal=bone == "femur")
        if bone == "femur":
            if "medial_epicondyle" in lm and "lateral_epicondyle" in lm:
                x_hint = sign * (lm["lateral_epicondyle"] - lm["medial_epicondyle"])
                origin = (lm["lateral_epicondyle"] + lm["medial_epicondyle"]) / 2
        elif bone == "tibia":
            if "medial_tibial_plateau" in lm and "lateral_tibial_plateau" in lm:
                x_hint = sign * (lm["lateral_tibial_plateau"] - lm["medial_tibial_plateau"])
                origin = (lm["lateral_tibial_plateau"] + lm["medial_tibial_plateau"]) / 2
        elif "patella_center" in lm:
            origin = lm["patella_center"]
        frames[bone] = _frame(z, x_hint, origin)
    return frames


def flex(femur_frame: np.ndarray, deg: float) -> np.ndarray:
    """(4, 4) world -> world rigid turn by ``deg`` about the femur frame's x axis through
    its origin that adds ``deg`` to the Grood & Suntay flexion of a bone moved by it (the
    distal end moves posterior), on either knee: the frames' x is the patient's right on
    both, and the mirroring of a left knee leaves a turn about x unchanged."""
    r = rotation_matrix(femur_frame[:3, 0] * np.deg2rad(-deg))
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = femur_frame[:3, 3] - r @ femur_frame[:3, 3]
    return m


def flexion_moves(femur_frame: np.ndarray, deg: float, held: str = "femur") -> dict[str, np.ndarray]:
    """World -> world moves of each bone that flex the knee by ``deg`` away from the CT's
    posture (the soft tissue goes with the femur), the ``held`` bone left where it is."""
    tib = flex(femur_frame, deg)
    moves = {"femur": np.eye(4), "tibia": tib, "fibula": tib, "patella": flex(femur_frame, PATELLA_RATIO * deg)}
    if held not in moves:
        raise ValueError(f"held: expected one of {sorted(moves)}, got {held!r}")
    back = np.linalg.inv(moves[held])
    return {b: back @ m for b, m in moves.items()}


def group_flexion(femur_frame: np.ndarray, bone: str, group: str, deg: float) -> np.ndarray:
    """(4, 4) world -> world move of a bone group (``"tibia+fibula"``: its members move
    together) relative to ``bone`` held still, when the knee flexes by ``deg``
    (:func:`flexion_moves`): where the group goes if the radiograph's knee is flexed
    ``deg`` away from the CT's posture."""
    return flexion_moves(femur_frame, deg, held=bone)[group.split("+")[0]]


def femur_frame_of(labels: np.ndarray, spacing: Sequence[float] | float, origin: Sequence[float] | np.ndarray | None,
                   values: Mapping[str, int] | None = None, to: np.ndarray | None = None) -> np.ndarray | None:
    """The femur's anatomical frame of a label map on the grid ``origin + ijk * spacing``
    (a RAS-oriented CT's bone frame), mapped by ``to`` (e.g. into a prepared bone's
    frame); None where the label map holds no femur. Without landmarks the frame does
    not depend on the knee's side, so no fibula is needed to tell it."""
    from .data.bone import BONES

    table = dict(BONES if values is None else values)
    sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,))
    affine = np.diag([*sp, 1.0])
    affine[:3, 3] = -(np.asarray(labels.shape) - 1) / 2 * sp if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)  # as prepare_bone
    try:
        frame = anatomical_frames(labels, affine, {"femur": table["femur"]} if "femur" in table else {}, "right").get("femur")
    except ValueError:  # a femur of a few voxels
        return None
    return None if frame is None else (frame if to is None else to @ frame)
