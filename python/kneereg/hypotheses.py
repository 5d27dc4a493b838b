"""Registration, stage 2: the global RANSAC-PnP solve and its hypotheses -- the best
consensus, the best among the matches earlier ones leave, each view's own solve, and
turns about the bone's long axis (a mixin of :class:`kneereg.register.Registrar`)."""

from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np

from .geometry import Pose, Projector, rotation_matrix
from .metrics import mean_point_distance_mm
from .outcome import Registration
from .pnp import solve_pnp, solve_pnp_multiview

__all__ = ["GlobalSolve", "in_view_share"]


def _long_axis(points: np.ndarray) -> np.ndarray:
    """Unit principal axis (largest spread) of ``(N, 3)`` points about their mean."""
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    return np.linalg.eigh(p.T @ p)[1][:, -1]


def _verified_similarity(r: Registration, screen: bool = False) -> float:
    """The similarity a refined candidate reached (the global pose's if refinement was
    not kept; ``screen``: on the screening levels); -inf for failed candidates, so a
    success always outranks them."""
    rep = (r.refinement or {}).get("screen", r.refinement) if screen else r.refinement
    if not r.success or not rep:
        return float("-inf")
    v = rep["similarity_after"] if rep["applied"] else rep["similarity_before"]
    return float(v) if np.isfinite(v) else float("-inf")


def in_view_share(pose: Pose, points: np.ndarray, projectors: Sequence[Projector], rel: Sequence[np.ndarray]) -> float:
    """The least share, over the views, of ``points`` (``(N, 3)``, the pose's bone
    frame) in view (:meth:`~kneereg.geometry.Projector.in_view`: between the source and
    the detector and onto it): a pose that puts the bone beside the image, or beyond the
    detector, cannot be what the image shows."""
    p = np.asarray(points, dtype=np.float64)
    if not len(p):
        return 0.0
    shares = []
    for pr, r in zip(projectors, rel):
        m = np.asarray(r, dtype=np.float64) @ pose.matrix
        shares.append(float(pr.in_view(p @ m[:3, :3].T + m[:3, 3]).mean()))
    return min(shares) if shares else 0.0


def _spun(pose: Pose, axis: np.ndarray, deg: float) -> Pose:
    """``pose`` turned ``deg`` about the bone-frame ``axis`` through the bone's origin
    (its centroid in the prepared frame), in any camera frame."""
    return Pose(pose.R @ rotation_matrix(axis * np.deg2rad(deg)), pose.t)


def _pick(sims: Sequence[float], margin: float) -> int:
    """The hypothesis kept: the first (best consensus) unless the most similar other
    beats it by more than ``margin`` -- on a near-symmetric bone (patella) two
    unconverged poses score alike."""
    if len(sims) < 2:
        return 0
    k = 1 + int(np.argmax(sims[1:]))
    return k if sims[k] > sims[0] + margin else 0


def _to_finish(candidates: Sequence[Registration], screened: Sequence[float], points: np.ndarray, finish: int | None,
               merge_mm: float | None) -> tuple[list[int], dict[int, int]]:
    """Which screened hypotheses to finish: the best consensus (0) first, then the rest by
    ``screened`` similarity, at most ``finish`` of them; with ``merge_mm``, one whose pose
    lies within that mean distance over ``points`` of one already chosen is left out and
    recorded as merged into it. Returns ``(finished, {merged: finished it joined})``."""
    order = [0] + sorted(range(1, len(candidates)), key=lambda i: -screened[i])
    pts = np.asarray(points, dtype=np.float64)
    pose = [None if c.pose is None else c.pose.matrix for c in candidates]
    finished: list[int] = []
    merged: dict[int, int] = {}
    for i in order:
        if finish is not None and len(finished) >= finish:
            break
        if merge_mm is not None and pose[i] is not None:
            near = next((j for j in finished if pose[j] is not None and mean_point_distance_mm(pts, pose[i], pose[j]) <= merge_mm), None)
            if near is not None:
                merged[i] = near
                continue
        finished.append(i)
    return finished, merged


def _same_pose(a: Pose, b: Pose, deg: float = 5.0, mm: float = 10.0) -> bool:
    """Whether two poses differ by less than ``deg`` of rotation and ``mm`` of translation."""
    cos = (np.trace(a.R.T @ b.R) - 1.0) / 2.0
    return bool(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < deg and np.linalg.norm(a.t - b.t) < mm)


class GlobalSolve:
    """The global solve: PnP on the matches with the consensus checks, and the view hypotheses."""

    def _rank(self, r: Registration, points: np.ndarray, projectors: Sequence[Projector], rel: Sequence[np.ndarray], screen: bool = False) -> float:
        """What hypotheses compete on: :func:`_verified_similarity`, or -inf when the pose
        puts less than ``min_in_view`` of the bone's ``points`` in view (:func:`in_view_share`)."""
        if r.pose is None or in_view_share(r.pose, points, projectors, rel) < self.schedule_options.min_in_view:
            return float("-inf")
        return _verified_similarity(r, screen)

    def _solve(self, matches: list[dict], projectors: Sequence[Projector], rel: Sequence[np.ndarray], keep: list[np.ndarray]) -> Registration:
        """RANSAC-PnP on the matches selected by ``keep`` (per view), consensus checks;
        inlier masks are over all of each view's matches (timings are the caller's)."""
        timings: dict[str, float] = {}
        opts = dict(threshold=self.solve_options.threshold_px, max_iterations=self.solve_options.ransac_iterations, seed=self.seed)
        n_all = [len(m["uv"]) for m in matches]
        idx = [np.flatnonzero(k) for k in keep]
        n = [len(i) for i in idx]
        sub = [{key: m[key][i] for key in ("uv", "points", "weights", "point_index")} for m, i in zip(matches, idx)]

        def full(masks: list[np.ndarray]) -> list[np.ndarray]:
            out = [np.zeros(k, bool) for k in n_all]
            for o, i, msk in zip(out, idx, masks):
                o[i[msk]] = True
            return out

        if sum(n) < 6:
            return Registration(False, f"too few matches left ({sum(n)}; need >= 6)", None, None, None, None, None, [np.zeros(k, bool) for k in n_all], matches, timings)
        if len(matches) == 1:
            res = solve_pnp(sub[0]["uv"], sub[0]["points"], projectors[0].K, weights=sub[0]["weights"], **opts)
            inliers = [np.asarray(res.inliers, bool)]
        else:
            views = [(m["uv"], m["points"], pr.K, r) for m, pr, r in zip(sub, projectors, rel) if len(m["uv"])]
            res = solve_pnp_multiview(views, weights=[m["weights"] for m in sub if len(m["uv"])], **opts)
            inl = res.inliers if isinstance(res.inliers, list) else np.split(np.asarray(res.inliers, bool), np.cumsum([k for k in n if k])[:-1])
            it = iter(inl)
            inliers = [np.asarray(next(it), bool) if k else np.zeros(0, bool) for k in n]
        if not res.success:
            return Registration(False, res.reason, None, None, None, None, None, full(inliers), matches, timings, res)
        n_in = int(sum(int(i.sum()) for i in inliers))
        distinct = len(np.unique(np.concatenate([m["point_index"][i] for m, i in zip(sub, inliers)])))
        if n_in < self.solve_options.min_inlier_ratio * sum(n_all) or distinct < self.solve_options.min_distinct_points:
            reason = f"weak consensus: {n_in}/{sum(n_all)} inliers on {distinct} distinct CT points (need >= {self.solve_options.min_inlier_ratio:.0%} and >= {self.solve_options.min_distinct_points})"
            return Registration(False, reason, None, None, None, None, None, full(inliers), matches, timings, res)
        pose = Pose.from_matrix(res.pose)
        return Registration(True, "ok", pose, None, res.covariance, res.std_rotation_deg, res.std_translation_mm, full(inliers), matches, timings, res)

    def _view_hypotheses(self, matches: list[dict], projectors: Sequence[Projector], rel: Sequence[np.ndarray], known: list[Registration],
                         repeats: list[tuple[int, Registration]] | None = None) -> list[tuple[int, Registration]]:
        """Each view's own best consensus (one-view RANSAC-PnP on its matches), mapped to
        the first view's camera frame; skipped when it fails or repeats a known pose
        (5 deg and 10 mm) -- those that repeat one of ``known`` go to ``repeats``, for
        :meth:`~kneereg.register.Registrar.register`'s second look.

        A view whose matches are good can be outvoted in the joint solve by another
        view's wrong but self-consistent ones; its own solve then still reaches the
        refinement, which settles it on both images. Neither a consensus count (the
        wrong joint pose explains most of this view's matches too) nor a comparison up
        to this view's depth (the joint pose is often this view's pose pushed to
        another depth) tells when it is needed. (Covariance dropped: it is the one-view
        solve's, in that view's frame.)
        """
        out: list[tuple[int, Registration]] = []
        poses = [c.pose for c in known if c.pose is not None]
        for v, (m, pr) in enumerate(zip(matches, projectors)):
            if len(m["uv"]) < 6:
                continue
            one = self._solve([m], [pr], [np.eye(4)], [np.ones(len(m["uv"]), bool)])
            if not one.success or one.pose is None:
                continue
            pose = Pose.from_matrix(np.linalg.inv(rel[v]) @ one.pose.matrix)
            inliers = [one.inliers[0] if k == v else np.zeros(len(mm["uv"]), bool) for k, mm in enumerate(matches)]
            hyp = replace(one, pose=pose, inliers=inliers, matches=matches, covariance=None, std_rotation_deg=None, std_translation_mm=None)
            if any(_same_pose(pose, q) for q in poses):
                if repeats is not None and any(c.pose is not None and _same_pose(pose, c.pose) for c in known):
                    repeats.append((v, hyp))
                continue
            poses.append(pose)
            out.append((v, hyp))
        return out
