"""Registration, stage 3: scheduling the intensity refinement of the hypotheses --
what is rendered, the coarse screen, the display map undone, the other bones placed,
the last pass (a mixin of :class:`kneereg.register.Registrar`; the refinement itself is
:mod:`kneereg.refine`)."""

from __future__ import annotations

import inspect
import time
from dataclasses import replace
from typing import Any, Mapping, Sequence

import numpy as np

from .geometry import Pose, Projector
from .hypotheses import _long_axis, _pick, _spun
from .options import LAST_PASS_FINE_SIGMA, REFINE_DEFAULTS, SPIN_DEFAULTS
from .outcome import PreparedCT, Registration, Seed
from .volume import Volume

__all__ = ["RefinementSchedule", "REFINE_DEFAULTS", "SPIN_DEFAULTS", "LAST_PASS_FINE_SIGMA"]


def _refine_option(options: dict, name: str) -> Any:
    """``options[name]``, or :func:`~kneereg.refine.refine_pose`'s default for it."""
    from .refine import refine_pose

    return options[name] if name in options else inspect.signature(refine_pose).parameters[name].default


def _refine_levels(options: dict) -> int:
    """How many pyramid levels a refinement with ``options`` runs."""
    return len(_refine_option(options, "levels"))


class RefinementSchedule:
    """Refinement of a registration's hypotheses with the registrar's options."""

    def _refine_in_view(self, c: Registration, v: int, points: np.ndarray, images: Sequence[np.ndarray], projectors: Sequence[Projector],
                        vols: tuple[Volume, Volume | None], rel: Sequence[np.ndarray], level_range: tuple[int, int] | None = None,
                        fixed: list[tuple[Volume, Pose]] | None = None) -> None:
        """Refine view ``v``'s own hypothesis on that view alone first (on the coarse
        levels: ``level_range``, default all but the finest), with its spins about the
        long axis of the bone's ``points`` competing as in a one-view registration (out-of-view
        poses ranked last, :meth:`~kneereg.hypotheses.GlobalSolve._rank`), and start the
        joint refinement from the winner (in place): a one-view pose's depth is loose by
        tens of mm, which the other views see as an in-plane shift beyond the joint
        refinement's reach."""
        assert c.pose is not None
        if level_range is None:
            # the coarse levels are enough to bring it within the joint refinement's reach
            n = _refine_levels(self.schedule_options.refine_options)
            level_range = (0, n - 1) if n > 1 else None
        base = replace(c, pose=Pose.from_matrix(rel[v] @ c.pose.matrix), timings_ms={})
        axis = _long_axis(points)
        tries = [base] + [replace(base, pose=_spun(base.pose, axis, d)) for d in self.schedule_options.spin_deg]
        in_view = [(fv, Pose.from_matrix(rel[v] @ fp.matrix)) for fv, fp in fixed or ()]
        for t in tries:
            self._refine(t, [images[v]], [projectors[v]], vols, [np.eye(4)], level_range=level_range, fixed=in_view)
        best = tries[_pick([self._rank(t, points, [projectors[v]], [np.eye(4)]) for t in tries], self.schedule_options.hypothesis_margin)]  # type: ignore[attr-defined]
        assert best.pose is not None
        c.pose = Pose.from_matrix(np.linalg.inv(rel[v]) @ best.pose.matrix)

    def _refine_volume(self, ct: PreparedCT) -> tuple[Volume, Volume | None]:
        """What the refinement renders: the bone (its contrast over soft tissue, or its
        attenuation) and the context rendered with it (the soft tissue, or None)."""
        from .refine import bone_contrast

        if self.schedule_options.refine_volume == "attenuation":
            return ct.bone.volume, None
        if self.schedule_options.refine_volume == "tissue" and ct.context is None:
            raise ValueError("refine_volume='tissue' needs the CT's soft tissue: prepare the CT with this registrar")
        return bone_contrast(ct.bone.volume), ct.context if self.schedule_options.refine_volume == "tissue" else None

    def _tissue_moved(self, ct: PreparedCT, known: list[tuple[Volume, Pose]], carrier: Pose | None) -> tuple[tuple[Volume, Volume | None], list[tuple[Volume, Pose]]]:
        """What the refinement renders and holds: :meth:`_refine_volume`, and ``known``
        -- with the context moved to ``carrier``'s pose (a placed bone, CT -> first
        camera) and held there when given, so that only the bone moves."""
        vols = self._refine_volume(ct)
        if carrier is None or vols[1] is None:
            return vols, known
        return (vols[0], None), known + [(vols[1], Pose.from_matrix(carrier.matrix @ ct.bone.bone_to_ct()))]

    def _refine_linearized(self, out: Registration, images: Sequence[np.ndarray], projectors: Sequence[Projector], vols: tuple[Volume, Volume | None], rel: Sequence[np.ndarray],
                           others: list[tuple[str, Volume]] | None = None, seed: Seed | None = None,
                           known: list[tuple[Volume, Pose]] | None = None,
                           others_starts: Mapping[str, np.ndarray] | None = None) -> None:
        """Undo the radiographs' display map and refine ``out`` again (in place).

        ``display_gamma="auto"`` estimates the map for radiographs (``refine_volume=
        "tissue"``: the DRR is attenuation there) at ``out``'s refined pose, since at the
        global poses the estimate was unreliable (measurements: docs/registration.md); a
        number uses it as given, None (or bone-only DRRs) skips it. A tracking ``seed``
        gives the other bones' starts, the map found before and the first level;
        ``known`` (volume, pose) bones are rendered where they are, not placed;
        ``others_starts``: where the other groups start (:meth:`_refine_others`), unless
        the seed carries placements.
        """
        from .display import estimate_display_gamma, linearize_display

        g = self.schedule_options.display_gamma
        if out.pose is None:
            return
        others, known = others or [], known or []
        if g is None or (g == "auto" and self.schedule_options.refine_volume != "tissue"):
            if not others:
                return
            g = None  # no display map to undo; the last pass still places the other bones
        at_posture = known + [(v, out.pose) for _, v in others]
        gamma_note = None
        if g == "auto" and seed is not None and seed.display_gamma is not None:
            g = float(seed.display_gamma)
        if g == "auto":
            try:
                g = estimate_display_gamma(list(images), vols[0], out.pose, list(projectors), view_poses=list(rel) if len(images) > 1 else None,
                                           context=vols[1], psf_px=self.schedule_options.refine_options.get("psf_px", 0.0), fixed=at_posture)
            except ValueError as e:  # e.g. the pose puts the bone outside the image: nothing to estimate from
                g, gamma_note = None, f"display map not estimated: {e}"
        first = out.refinement or {}
        lin = [linearize_display(a, 1.0 if g is None else float(g)) for a in images]  # gamma 1 only rescales
        levels = (seed.first_level, _refine_levels(self.schedule_options.refine_options)) if seed is not None and seed.first_level else None
        extra = dict(seed.refine_options) if seed is not None else {}
        placed, report = self._refine_others(out.pose, others, lin, projectors, vols, rel, seed.others if seed is not None else others_starts, levels, known,
                                             refine=seed is None or seed.place_others, options=extra)
        self._refine(out, lin, projectors, vols, rel, level_range=levels, fixed=known + placed, options={**self._last_pass_options(), **extra})
        second = out.refinement or {}
        # the report keeps the first pass and nests the second (on the linearised images);
        # ``hypotheses`` keep the poses they were chosen among, before this pass
        out.refinement = {**first, "applied": bool(first.get("applied") or second.get("applied")), "display_gamma": None if g is None else float(g), "linearized": second}
        if gamma_note:
            out.refinement["display_gamma_note"] = gamma_note
        if report:
            out.refinement["other_bones"] = report
            # where the groups started: what a calibration's rows must share to vouch for it
            out.refinement["others_start"] = "seed" if seed is not None else ("flexion" if others_starts else "posture")
            out.refinement["others_flexion_deg"] = list(self.schedule_options.others_flexion_deg) if others_starts else []

    def _others_flexion(self, ct: PreparedCT, others: Sequence[tuple[str, Volume]]) -> dict[str, np.ndarray] | None:
        """``{group: (k, 4, 4)}``: the starts of :attr:`ScheduleOptions.others_flexion_deg`
        relative to this bone, in its prepared frame -- the CT's posture flexed about the
        femur's axis (:func:`kneereg.anatomy.group_flexion`); None when off, when nothing
        is to be placed, or without the femur's frame (``ct.femur_frame``)."""
        from .anatomy import group_flexion
        from .data.bone import BONES

        degs, bone = self.schedule_options.others_flexion_deg, self.model.config.bone
        if not degs or not others or ct.femur_frame is None or bone not in BONES:  # e.g. the label-free knee model
            return None
        return {name: np.stack([group_flexion(ct.femur_frame, bone, name, d) for d in degs]) for name, _ in others}

    def _last_pass_runs(self, others: Sequence[tuple[str, Volume]]) -> bool:
        """Whether :meth:`_refine_linearized` refines again (a display map to undo, or
        ``others``, bones to place)."""
        g = self.schedule_options.display_gamma
        return bool(others) or (g is not None and not (g == "auto" and self.schedule_options.refine_volume != "tissue"))

    def _last_pass_options(self) -> dict:
        """The last pass's refinement options: the finest level's local window widened to
        :data:`LAST_PASS_FINE_SIGMA` (see ``last_pass_options``), then the user's."""
        n = _refine_levels(self.schedule_options.refine_options)
        ls = _refine_option(self.schedule_options.refine_options, "local_sigma")
        per = [float(x) for x in (ls if isinstance(ls, (list, tuple)) else [ls] * n)]
        per[-1] = max(per[-1], LAST_PASS_FINE_SIGMA)
        return {"local_sigma": tuple(per), **self.schedule_options.last_pass_options}

    def _placed_others(self, ct: PreparedCT) -> list[tuple[str, Volume]]:
        """The other bones to place by refinement: radiographs (``refine_volume="tissue"``)
        with ``other_bones="refine"``; bone-only DRRs hold none."""
        return ct.others if self.schedule_options.other_bones == "refine" and self.schedule_options.refine_volume == "tissue" else []

    def _known_others(self, ct: PreparedCT, placed: Mapping[str, Pose] | None) -> tuple[list[tuple[Volume, Pose]], list[tuple[str, Volume]]]:
        """Split :meth:`_placed_others` by ``placed`` (``{bone: CT world -> first
        camera}``): the groups one of whose bones is placed, as ``(volume, prepared
        frame -> first camera)`` pairs to render, and the rest, to place by refinement."""
        others = self._placed_others(ct)
        if not placed:
            return [], others
        for name, pose in placed.items():
            if not isinstance(pose, Pose):
                raise TypeError(f"placed[{name!r}]: expected a kneereg.Pose (CT world -> first camera), got {type(pose).__name__}")
        to_ct = ct.bone.bone_to_ct()
        known, rest = [], []
        for name, vol in others:
            lead = next((b for b in name.split("+") if b in placed), None)
            if lead is None:
                rest.append((name, vol))
            else:
                known.append((vol, Pose.from_matrix(placed[lead].matrix @ to_ct)))
        return known, rest

    def _refine_others(self, pose: Pose, others: list[tuple[str, Volume]], images: Sequence[np.ndarray], projectors: Sequence[Projector],
                       vols: tuple[Volume, Volume | None], rel: Sequence[np.ndarray],
                       others_from: Mapping[str, np.ndarray] | None = None, level_range: tuple[int, int] | None = None,
                       known: list[tuple[Volume, Pose]] | None = None, refine: bool = True,
                       options: Mapping[str, Any] | None = None) -> tuple[list[tuple[Volume, Pose]], dict]:
        """Place the other bones: each group refined in turn from the CT posture (relative
        to ``pose``) -- or from ``others_from[name]``, its placement relative to this
        bone found before (the previous frame of a sequence; a (k, 4, 4) stack: k starts,
        e.g. the posture flexed, screened by the image similarity at each, the most
        similar refined) -- with this bone, its
        context and the other groups held where they are; a group stays at its start
        when its refinement does not improve. ``level_range``: part of the pyramid;
        ``known``: (volume, pose) bones held where they are; ``refine=False`` keeps
        every group at its start (a tracked frame carrying the previous placements);
        ``options``: refinement keywords over the registrar's."""
        from .refine import refine_pose

        starts = {name: np.asarray(m, dtype=np.float64).reshape(-1, 4, 4) for name, m in (others_from or {}).items()}
        placed = [(v, Pose.from_matrix(pose.matrix @ starts[name][0]) if name in starts else pose) for name, v in others]
        report: dict[str, dict] = {}
        me = [(vols[0], pose)] + ([(vols[1], pose)] if vols[1] is not None else []) + list(known or ())
        screen = {"level_range": level_range, **self.schedule_options.refine_options, **(options or {}), "max_iters": 0, "restarts_deg": 0.0}
        screened: dict[str, list[float]] = {}
        for i, (name, v) in enumerate(others):
            if refine and name in starts and len(starts[name]) > 1:  # the most similar start, the other groups at theirs
                sims = [float(refine_pose(list(images), v, Pose.from_matrix(pose.matrix @ m), list(projectors), view_poses=list(rel) if len(images) > 1 else None,
                                          fixed=me + placed[:i] + placed[i + 1 :], **screen).similarity_before) for m in starts[name]]
                placed[i] = (v, Pose.from_matrix(pose.matrix @ starts[name][int(np.argmax(np.where(np.isfinite(sims), sims, -np.inf)))]))
                screened[name] = sims
        for i, (name, v) in enumerate(others):
            if not refine:
                report[name] = {"applied": False, "reason": "carried: placed on an earlier frame", "pose_from_posture": (np.linalg.inv(pose.matrix) @ placed[i][1].matrix).tolist()}
                continue
            rr = refine_pose(list(images), v, placed[i][1], list(projectors), view_poses=list(rel) if len(images) > 1 else None,
                             fixed=me + placed[:i] + placed[i + 1 :], **{"level_range": level_range, **self.schedule_options.refine_options, **(options or {})})
            kept = bool(rr.success and rr.improved)
            if kept:
                placed[i] = (v, rr.pose)
            report[name] = {"applied": kept, "reason": rr.reason, "pose_from_posture": (np.linalg.inv(pose.matrix) @ placed[i][1].matrix).tolist()}
            if name in screened:
                report[name]["start_similarities"] = screened[name]
        return placed, report

    def _refine(self, out: Registration, images: Sequence[np.ndarray], projectors: Sequence[Projector], vols: tuple[Volume, Volume | None], rel: Sequence[np.ndarray],
                level_range: tuple[int, int] | None = None, baseline: Pose | None = None, fixed: list | None = None, options: dict | None = None) -> None:
        """Intensity refinement of ``out.pose`` against ``vols`` (bone, context) in place,
        kept only if it improved on ``baseline`` (default: ``out.pose``); ``level_range``
        runs part of the pyramid (:func:`~kneereg.refine.refine_pose`)."""
        from .refine import refine_pose

        t = time.perf_counter()
        opts = {"level_range": level_range, **self.schedule_options.refine_options, **(options or {})}
        rr = refine_pose(list(images), vols[0], out.pose, list(projectors), view_poses=list(rel) if len(images) > 1 else None, context=vols[1],
                         baseline_pose=baseline, fixed=fixed, **opts)
        out.timings_ms["refine_ms"] = (time.perf_counter() - t) * 1e3
        kept = bool(rr.success and rr.improved)
        out.refinement = {"applied": kept, "reason": rr.reason, "similarity_before": rr.similarity_before, "similarity_after": rr.similarity_after}
        if kept:
            out.pose = rr.pose
            out.reason = "ok (refined)"
        best = rr.similarity_after if kept else rr.similarity_before
        if self.schedule_options.min_similarity is not None and not best >= self.schedule_options.min_similarity:
            out.success = False
            out.reason = f"verification failed: similarity {best:.3f} < min_similarity {self.schedule_options.min_similarity:.3f} (the pose does not explain the image)"

    def polish(self, out: Registration, images: Sequence[np.ndarray], projectors: Sequence[Projector], ct: PreparedCT, rel: Sequence[np.ndarray],
               fixed: list[tuple[Volume, Pose]], report_as: str = "polish", tissue_with: Pose | None = None, options: Mapping[str, Any] | None = None) -> None:
        """Refine a refined registration once more (in place): the finest pyramid level
        with the last pass's options, its display map undone, ``fixed`` (volume, pose)
        bones rendered where the caller puts them, the soft tissue at ``tissue_with``'s
        pose (CT -> first camera; ``register(tissue_with=)``) if given, ``options``
        (:func:`~kneereg.refine.refine_pose` keywords) over the last pass's. The report is kept as
        ``refinement[report_as]`` and stands in for the last pass
        (``refinement["linearized"]``) when it improved, as the verification reads it."""
        from .display import linearize_display

        if out.pose is None or not out.refinement:
            raise ValueError("polish: expected a refined registration with a pose")
        g = out.refinement.get("display_gamma")
        lin = [linearize_display(a, 1.0 if g is None else float(g)) for a in images]
        own, timings = dict(out.refinement), dict(out.timings_ms)
        n = _refine_levels(self.schedule_options.refine_options)
        vols, fixed = self._tissue_moved(ct, list(fixed), tissue_with)
        self._refine(out, lin, projectors, vols, rel, level_range=(n - 1, n), fixed=fixed, options={**self._last_pass_options(), **(options or {})})
        mine = out.refinement or {}
        out.timings_ms = {**timings, f"{report_as}_ms": out.timings_ms.get("refine_ms", 0.0)}
        out.refinement = {**own, "linearized": mine if mine.get("applied") else own.get("linearized"), report_as: mine}
        out.pose_ct = Pose.from_matrix(out.pose.matrix @ ct.bone.ct_to_bone)

    def refine_from(self, images: Sequence[np.ndarray], projectors: Sequence[Projector], ct: PreparedCT, init_pose: Pose, view_poses: Sequence[np.ndarray] | None = None) -> Registration:
        """Stand-alone intensity registration from a user's ``init_pose`` (prepared
        bone frame -> camera): no correspondences, just :mod:`kneereg.refine`."""
        rel = [np.eye(4)] + [Pose.from_matrix(v).matrix for v in (view_poses or [])]
        out = Registration(True, "init", init_pose, None, None, None, None, [], [], {})
        vols = self._refine_volume(ct)
        self._refine(out, images, projectors, vols, rel)
        self._refine_linearized(out, images, projectors, vols, rel, self._placed_others(ct))
        if not out.refinement or not out.refinement["applied"]:
            out.success = False
            out.reason = f"refinement did not improve the initial pose: {out.refinement['reason'] if out.refinement else ''}"
        out.pose_ct = Pose.from_matrix(out.pose.matrix @ ct.bone.ct_to_bone)  # type: ignore[union-attr]
        return out
