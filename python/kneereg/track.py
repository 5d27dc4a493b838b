"""Sequences: many frames of one CT, each started from the previous frame's pose.

The CT is prepared once. Frame 0 is registered init-free (global solve + refinement)
unless a start pose is given. Every later frame is *tracked*: refined from a
:class:`~kneereg.outcome.Seed` (``Registrar.register(seed=...)``: no global solve, no
spins) and verified like any registration; the other bones in its DRRs start where the
previous frame placed them (relative to this bone), the display map found on the last
verified frame is undone at once (no pass on the raw images, no new estimate), and
the refinement may skip coarse pyramid levels (``TrackOptions.first_level``). The seed is the previous frame's
pose, verified or not (tracking goes on through frames the verification refuses;
their verdicts say so). After two verified frames in a row the seed is *predicted*
(``TrackOptions.predict``): the motion between them repeated once more
(:func:`predict_pose`), so a knee moving steadily starts where it will be, not a
frame behind; a predicted seed that does not verify is tracked again from the
previous pose itself. A frame whose tracked pose does not verify
also gets the init-free search on every ``retry_every``-th such frame in a row (default 10; 1: each),
and the search's pose replaces the tracked one only if it verifies -- so a track that
drifted is re-found as soon as a search verifies.
"""

from __future__ import annotations

import csv
import glob
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from .geometry import Pose, Projector
from .outcome import PreparedCT, Registration, Seed

__all__ = ["TrackOptions", "TRACK_REFINE_OPTIONS", "predict_pose", "read_sequence", "is_sequence", "is_frame_list", "track", "csv_row", "write_csv", "CSV_FIELDS"]

PREDICT_MAX_DEG = 10.0
PREDICT_MAX_MM = 20.0
"""The largest frame-to-frame motion (rotation about, and translation of, the bone
centroid) that :func:`predict_pose` extrapolates: a bigger step between two verified
frames is a jump (a re-found track, a cut in the sequence), not a velocity."""

TRACK_REFINE_OPTIONS: dict = {"jacobian": "analytic", "candidates": 1, "max_iters": (20, 6, 6)}
"""A tracked frame's refinement: the DRR's derivative in one pass instead of twelve probe
renders, and one damped step per iteration instead of three -- a neighbouring frame
starts close, where the capture range the probes and the extra steps buy is not needed,
and converges in fewer iterations than the init-free finest levels' twelve."""

CSV_FIELDS = ("frame", "radiographs", "mode", "success", "p_success", "reason",
              "rx_deg", "ry_deg", "rz_deg", "tx_mm", "ty_mm", "tz_mm", "time_ms")


@dataclass(frozen=True)
class TrackOptions:
    """How a sequence is followed.

    retry_every: while frames do not verify, run the init-free search on every n-th of
        them in a row (default 10; 1: every one, which re-finds a lost track soonest but
        costs a search -- a minute or two -- per frame through a stretch the
        verification refuses, such as a knee flexed past ~50 deg).
    first_level: tracked frames refine from this pyramid level on (default 1: the
        coarsest level is for capture range, and a neighbouring frame is close; 0 runs
        all levels, for frames that move far). Measurements: docs/registration.md.
    reuse_display_gamma: tracked frames undo the display map the last verified frame
        found (same detector) instead of estimating it again.
    others_every: refine the other bones' placements on every n-th tracked frame
        (1: each); in between they move with this bone, as placed before, and only this
        bone is refined. A frame after one that did not verify always places them.
    predict: after two verified frames in a row, start from the constant-velocity
        prediction (:func:`predict_pose`) instead of the last pose.
    hold_tissue: tracked frames render the soft tissue held at the seed's pose while the
        bone is refined (:attr:`~kneereg.outcome.Seed.hold_tissue`; False: it moves with the
        bone, and each probe renders the whole tissue box).
    refine_options: :func:`~kneereg.refine.refine_pose` keywords for the tracked frames'
        refinements, over the registrar's (default :data:`TRACK_REFINE_OPTIONS`; ``{}``
        refines them as an init-free registration does). Measurements: docs/registration.md.
    """

    retry_every: int = 10
    first_level: int = 1
    reuse_display_gamma: bool = True
    others_every: int = 1
    predict: bool = True
    hold_tissue: bool = True
    refine_options: Mapping[str, Any] = field(default_factory=lambda: dict(TRACK_REFINE_OPTIONS))

    def __post_init__(self) -> None:
        for name in ("retry_every", "first_level", "others_every"):
            v, low = getattr(self, name), 0 if name == "first_level" else 1
            if isinstance(v, bool) or not (isinstance(v, int) and v >= low):
                raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
        for name in ("reuse_display_gamma", "predict", "hold_tissue"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        from .options import check_refine_keywords

        check_refine_keywords("refine_options", self.refine_options)


def predict_pose(previous: Pose, current: Pose, max_deg: float = PREDICT_MAX_DEG, max_mm: float = PREDICT_MAX_MM) -> Pose | None:
    """The next frame's pose if the motion from ``previous`` to ``current`` (prepared
    bone frame -> camera, origin at the bone centroid) repeats: ``C P^-1 C``, exact for
    any constant screw motion. None when that motion turns the bone by more than
    ``max_deg`` or moves its centroid by more than ``max_mm``: a jump, not a velocity."""
    if previous.rotation_error_deg(current) > max_deg or np.linalg.norm(current.t - previous.t) > max_mm:
        return None
    return Pose.from_matrix(current.matrix @ np.linalg.inv(previous.matrix) @ current.matrix)


def read_sequence(spec: Sequence[str] | str, views: int = 1) -> list[list[str]]:
    """Frames of a sequence, each a list of ``views`` radiograph paths.

    ``spec``: a glob pattern (``'frames/*.png'``, sorted by name; with ``views = 2`` a
    second pattern gives the second view's frames, paired in order), or a text file
    (``.txt`` / ``.csv``) with one frame per line: its radiograph path(s), comma
    separated, relative to the file. Blank lines and ``#`` comments are skipped.
    """
    items = [spec] if isinstance(spec, str) else list(spec)
    if not items:
        raise ValueError("sequence: no frames given")
    if is_frame_list(items):
        if not Path(items[0]).is_file():
            raise FileNotFoundError(f"{items[0]}: no such frame list")
        base = Path(items[0]).parent
        frames = []
        for n, line in enumerate(Path(items[0]).read_text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            paths = [str(base / p.strip()) for p in line.split(",") if p.strip()]
            if len(paths) != views:
                raise ValueError(f"{items[0]}:{n}: expected {views} radiograph path(s) per line, got {len(paths)}")
            missing = [q for q in paths if not Path(q).exists()]
            if missing:  # fail before any frame is registered, not half-way through
                raise FileNotFoundError(f"{items[0]}:{n}: no such radiograph {missing[0]}")
            frames.append(paths)
        if not frames:
            raise ValueError(f"{items[0]}: no frames listed")
        return frames
    if len(items) != views:
        raise ValueError(f"sequence: expected {views} glob pattern(s) (one per view), got {len(items)}")
    columns = []
    for pat in items:
        found = sorted(glob.glob(os.path.expanduser(pat)))
        if not found:
            raise FileNotFoundError(f"{pat}: no radiograph matches this pattern")
        columns.append(found)
    if len({len(c) for c in columns}) != 1:
        raise ValueError(f"sequence: the views have different frame counts {[len(c) for c in columns]}")
    return [list(f) for f in zip(*columns)]


def is_frame_list(paths: Sequence[str]) -> bool:
    """Whether radiograph arguments are one frame-list file (``.txt`` / ``.csv``)."""
    return len(paths) == 1 and Path(paths[0]).suffix.lower() in (".txt", ".csv")


def is_sequence(paths: Sequence[str]) -> bool:
    """Whether radiograph arguments name a sequence (a glob pattern or a frame list)."""
    return any(glob.has_magic(p) for p in paths) or is_frame_list(paths)


def track(registrar, ct: PreparedCT, frames: Sequence[tuple[Sequence[np.ndarray], Sequence[Projector]]],
          view_poses: Sequence[np.ndarray] | None = None, options: TrackOptions = TrackOptions(),
          start: Pose | None = None) -> Iterator[tuple[str, Registration, float]]:
    """Register each frame ``(images, projectors)`` in turn; yields ``(mode, outcome,
    milliseconds)``. ``start``: a known pose (prepared frame -> camera) for frame 0."""
    pose: Pose | None = start
    verified: list[Pose] = []  # the poses of the last two frames, while both verified
    others: dict[str, np.ndarray] = {}  # the other bones' placement relative to this one, carried frame to frame
    gamma: float | None = None  # the display map of the last verified frame
    failed = 0  # frames in a row whose pose did not verify
    since = 0  # tracked frames since the other bones were last placed
    for images, projectors in frames:
        t0 = time.perf_counter()
        out: Registration | None = None
        mode = "search"
        if pose is not None:
            place = failed > 0 or not others or since + 1 >= options.others_every
            ahead = predict_pose(verified[0], verified[1]) if options.predict and len(verified) == 2 else None

            def from_pose(p: Pose) -> Registration:
                seed = Seed(p, others, gamma if options.reuse_display_gamma else None, options.first_level, place, options.hold_tissue, options.refine_options)
                return registrar.register(images, projectors, ct, view_poses=view_poses, refine=True, seed=seed)

            out = from_pose(pose if ahead is None else ahead)
            if ahead is not None and not out.success:  # the motion changed: from where the knee was
                again = from_pose(pose)
                if again.success:
                    out = again
            mode = "tracked"
            since = 0 if place else since + 1
        if (out is None or not out.success) and failed % options.retry_every == 0:
            found = registrar.register(images, projectors, ct, view_poses=view_poses, refine=True)
            if out is None or found.success:  # else keep the tracked (unverified) pose
                out, mode = found, "search"
        if out is None:  # nothing to track from yet, and this frame is not a retry
            out = Registration(False, f"no pose to track from yet; the init-free search runs on every {options.retry_every}th frame", None, None, None, None, None, [], [], {})
            mode = "skipped"
        failed = 0 if out.success else failed + 1
        verified = ([*verified, out.pose][-2:] if out.success and out.pose is not None else [])
        if out.success and (out.refinement or {}).get("display_gamma") is not None:
            gamma = float(out.refinement["display_gamma"])  # type: ignore[index]
        if out.pose is not None:
            pose = out.pose
            placed = ((out.refinement or {}).get("other_bones") or {})
            others = {name: np.asarray(r["pose_from_posture"]) for name, r in placed.items()}
        yield mode, out, (time.perf_counter() - t0) * 1e3


def csv_row(index: int, radiographs: Sequence[str], mode: str, out: Registration, world: np.ndarray | None, ms: float) -> dict:
    """One ``poses.csv`` row (world -> camera pose as ZXY Euler degrees and mm)."""
    row: dict = {"frame": index, "radiographs": ";".join(radiographs), "mode": mode, "success": out.success,
                 "p_success": "" if out.p_success is None else f"{out.p_success:.4f}", "reason": out.reason, "time_ms": f"{ms:.0f}"}
    if world is not None:
        p = Pose.from_matrix(world)
        row.update(zip(("rx_deg", "ry_deg", "rz_deg"), (f"{x:.4f}" for x in p.euler_zxy(degrees=True))))
        row.update(zip(("tx_mm", "ty_mm", "tz_mm"), (f"{x:.4f}" for x in world[:3, 3])))
    return row


def write_csv(path: str | os.PathLike, rows: Sequence[dict]) -> None:
    """Write every row so far to ``path`` atomically (a killed run leaves a whole file)."""
    from .io.atomic import atomic_path

    with atomic_path(path, suffix=".csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_FIELDS))
        w.writeheader()
        w.writerows(rows)
