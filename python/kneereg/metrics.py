"""Registration metrics of the paper's protocol (section 4.2; DESIGN.md "Metrics").

* mTRE: mean distance between the bone's points under the estimated and true pose.
* The camera-frame error split into *in-plane* (detector-parallel) and *depth* (along
  the ray from the source through the bone centre under the true pose) components.
* Rotation error (deg) and translation error (mm, of the bone centroid).
* Correspondence accuracy: share of matched points within 3 px of their true projection.
* Aggregates: median mTRE, success rate SR = share with mTRE < 5 mm, and means of the
  other errors over successful solves.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

import numpy as np

from .geometry import Pose, Projector

__all__ = ["PoseErrors", "pose_errors", "mean_point_distance_mm", "correspondence_accuracy", "summarize", "SUCCESS_MM"]

SUCCESS_MM = 5.0  # mTRE threshold of a successful registration (paper, section 4.2)


@dataclass
class PoseErrors:
    """Errors of one estimated pose against the truth (mm, degrees)."""

    mtre: float
    in_plane: float
    depth: float
    rotation_deg: float
    translation_mm: float

    def as_dict(self) -> dict:
        return asdict(self)


def pose_errors(points: np.ndarray, estimate: Pose, truth: Pose) -> PoseErrors:
    """Errors of ``estimate`` for the bone-frame ``points`` ``(N, 3)`` (mm).

    In-plane and depth are means over points of the error's components perpendicular
    to and along the viewing ray through the bone centroid (true pose).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points: expected a non-empty (N, 3) array, got shape {pts.shape}")
    err = estimate.apply(pts) - truth.apply(pts)  # (N, 3) camera frame
    centre = truth.apply(pts.mean(0, keepdims=True))[0]
    ray = centre / np.linalg.norm(centre)
    along = err @ ray
    perp = err - along[:, None] * ray
    c = pts.mean(0, keepdims=True)
    return PoseErrors(
        mtre=float(np.linalg.norm(err, axis=1).mean()),
        in_plane=float(np.linalg.norm(perp, axis=1).mean()),
        depth=float(np.abs(along).mean()),
        rotation_deg=truth.rotation_error_deg(estimate),
        translation_mm=float(np.linalg.norm(estimate.apply(c) - truth.apply(c))),
    )


def mean_point_distance_mm(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance (mm) between ``points`` ``(N, 3)`` mapped by two ``(4, 4)`` rigid
    transforms: how far apart two poses of one bone are (the mTRE of one against the other)."""
    pa = points @ a[:3, :3].T + a[:3, 3]
    pb = points @ b[:3, :3].T + b[:3, 3]
    return float(np.linalg.norm(pa - pb, axis=1).mean())


def reprojection_errors(pixels_uv: np.ndarray, points: np.ndarray, pose: Pose, projector: Projector) -> np.ndarray:
    """``(M,)`` distances (px) between each matched pixel and where ``pose`` projects its point.

    Args:
        pixels_uv: ``(M, 2)`` matched pixel coordinates ``(u, v)``.
        points: ``(M, 3)`` matched bone-frame points.
    """
    uv = np.asarray(pixels_uv, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    if uv.shape[0] != pts.shape[0]:
        raise ValueError(f"pixels_uv and points: expected equal lengths, got {uv.shape[0]} and {pts.shape[0]}")
    xc = pose.apply(pts).reshape(-1, 3)
    proj = (xc @ projector.K.T)[:, :2] / xc[:, 2:3]
    return np.linalg.norm(proj - uv, axis=1)


def correspondence_accuracy(pixels_uv: np.ndarray, points: np.ndarray, truth: Pose, projector: Projector, radius_px: float = 3.0) -> float:
    """Share of matches whose 3D point projects within ``radius_px`` of its pixel
    (arguments as :func:`reprojection_errors`)."""
    err = reprojection_errors(pixels_uv, points, truth, projector)
    return float((err < radius_px).mean()) if len(err) else 0.0


def summarize(rows: Iterable[dict], threshold_mm: float = SUCCESS_MM) -> dict:
    """Aggregate per-case rows (each with ``mtre``, ``in_plane``, ``depth``,
    ``rotation_deg``, ``translation_mm`` and optionally ``corr_acc``, ``time_ms``).

    A failed solve counts with ``mtre = inf``: ``solved`` False, or (rows without
    ``solved``) ``success`` False. Rows with ``solved`` keep ``success`` for the
    verification's verdict: ``reported`` is the share said to succeed, ``precision``
    the share of those within ``threshold_mm`` and ``recall`` the share of the rows
    within it that were said to succeed.
    """
    rows = list(rows)
    if not rows:
        raise ValueError("rows: expected at least one registration result")
    solved = [bool(r.get("solved", r.get("success", True))) for r in rows]
    mtre = np.array([r["mtre"] if s else np.inf for r, s in zip(rows, solved)], dtype=float)
    ok = mtre < threshold_mm
    out: dict = {"n": len(rows), "median_mtre": float(np.median(mtre)), "sr": float(ok.mean())}
    if any("solved" in r for r in rows):
        said = np.array([bool(r.get("success", True)) for r in rows])
        out["reported"] = float(said.mean())
        out["precision"] = float(ok[said].mean()) if said.any() else float("nan")
        out["recall"] = float(said[ok].mean()) if ok.any() else float("nan")
    for key in ("in_plane", "depth", "rotation_deg", "translation_mm"):
        vals = np.array([r[key] for r, good in zip(rows, ok) if good], dtype=float)
        out[f"mean_{key}"] = float(vals.mean()) if len(vals) else float("nan")
        all_vals = np.array([r[key] for r, s in zip(rows, solved) if s], dtype=float)
        out[f"median_{key}_all"] = float(np.median(all_vals)) if len(all_vals) else float("nan")
    for key in ("corr_acc", "time_ms"):
        vals = [r[key] for r in rows if key in r]
        if vals:
            out[f"median_{key}" if key == "time_ms" else f"mean_{key}"] = float(np.median(vals) if key == "time_ms" else np.mean(vals))
    return out


def format_table(rows: Sequence[tuple[str, dict]], columns: Sequence[tuple[str, str, str]]) -> str:
    """A markdown table: ``rows`` of (label, summary), ``columns`` of (key, header, fmt)."""
    head = "| setting | " + " | ".join(h for _, h, _ in columns) + " |"
    sep = "|---|" + "---|" * len(columns)
    lines = [head, sep]
    for label, s in rows:
        cells = []
        for key, _, fmt in columns:
            v = s.get(key, float("nan"))
            cells.append(fmt.format(v) if isinstance(v, (int, float)) and np.isfinite(v) else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
