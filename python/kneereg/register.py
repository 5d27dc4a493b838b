"""Registration: learned dense 2D-3D correspondences + RANSAC-PnP (paper section 3.5).

The CT side is computed once per CT (point features at N density-sampled points,
cached on disk by content hash); each radiograph is embedded, its confident pixels are
matched to points in feature space, and the pose follows from kneereg's RANSAC-PnP in
one global solve, with no initial pose and no renderer in the loop. Two calibrated
views are solved jointly with their known relative pose.

The stages, one module each, are mixins of :class:`Registrar`, which holds the options,
prepares the CT and runs them in order: :mod:`kneereg.matching` (embed + match),
:mod:`kneereg.hypotheses` (the global solve and its hypotheses), :mod:`kneereg.schedule`
(refinement of the hypotheses) and :mod:`kneereg.verify`; :mod:`kneereg.knee` runs one
registrar per bone for the whole knee.

Frames: a pose from :meth:`Registrar.register` maps the *prepared* bone frame (the CT
frame translated to the bone centroid, :mod:`kneereg.data.bone`) to the reference
camera; :attr:`Registration.pose_ct` maps the CT frame and
:meth:`Registration.pose_world` the file's world frame (NIfTI/DICOM affine).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch

from .anatomy import femur_frame_of
from .data.bone import prepare_bone
from .geometry import Pose, Projector
from .hypotheses import GlobalSolve, _long_axis, _pick, _spun, _to_finish, _verified_similarity, in_view_share
from .labels import sample_points
from .matching import Matching
from .models.model import CorrespondenceModel
from .outcome import PreparedCT, Registration, Seed
from .options import LAST_PASS_FINE_SIGMA, REFINE_DEFAULTS, SPIN_DEFAULTS, MatchOptions, ScheduleOptions, SolveOptions, split_options
from .schedule import RefinementSchedule, _refine_levels
from .verify import check_side, verify

__all__ = ["PreparedCT", "Registration", "Registrar", "default_model_path", "shipped_models", "model_id", "embedding_id", "REFINE_DEFAULTS", "SPIN_DEFAULTS",
           "LAST_PASS_FINE_SIGMA", "CALIBRATED_SCHEDULE"]

# schedule settings a calibration records (meta) from its rows: a registrar follows them
CALIBRATED_SCHEDULE: dict[str, Callable[[Any], Any]] = {"merge_mm": float, "others_flexion_deg": lambda v: tuple(float(d) for d in v)}

_ASSETS = Path(__file__).parent / "assets" / "models"


def shipped_models() -> list[str]:
    """The bones a model ships for (``python/kneereg/assets/models/<bone>.pt``)."""
    return sorted(p.stem for p in _ASSETS.glob("*.pt"))


def default_model_path(bone: str) -> Path:
    """The shipped checkpoint for ``bone`` (``python/kneereg/assets/models/<bone>.pt``)."""
    p = _ASSETS / f"{bone}.pt"
    if not p.is_file():
        raise FileNotFoundError(f"no shipped model for bone {bone!r}; shipped: {shipped_models()}")
    return p


def model_id(model: CorrespondenceModel) -> str:
    """A model's fingerprint (its config and weights): what calibrations are tied to."""
    return _weights_id(model, model.config.fingerprint())


def embedding_id(model: CorrespondenceModel) -> str:
    """The fingerprint of a model's 3-D embedding alone (its 3-D config and encoder
    weights): what landmark atlases are tied to, so a new 2-D side keeps them."""
    return _weights_id(model, model.config.embedding_fingerprint(), "encoder3d.")


def _weights_id(model: CorrespondenceModel, config: str, prefix: str = "") -> str:
    """16 hex digits of the hash of ``config`` and the weights named ``prefix*``."""
    return _hash_arrays(config, *[v.detach().cpu().numpy() for k, v in model.state_dict().items() if k.startswith(prefix)])[:16]


def _hash_arrays(*parts: object) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str((p.shape, p.dtype.str)).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(repr(p).encode())
    return h.hexdigest()[:32]


class Registrar(Matching, GlobalSolve, RefinementSchedule):
    """Register CTs to radiographs with a trained :class:`CorrespondenceModel`.

    Args:
        model: a model or the path of a checkpoint (``.pt``).
        match, solve, schedule: each stage's options (:mod:`kneereg.options`:
            :class:`~kneereg.options.MatchOptions`, :class:`~kneereg.options.SolveOptions`,
            :class:`~kneereg.options.ScheduleOptions`; defaults documented there).
        cache_dir: where CT features are cached (``None``: memory only).
        seed: point sampling and RANSAC seed.
        device: torch device of the model (``"cpu"``, ``"cuda"``, ...).
        threads: torch CPU threads for the encoders during registration (restored
            afterwards; None leaves torch's setting). Default 1: the networks are small,
            and under other load torch's intra-op threads spin against it.
        verification: the calibration of ``p_success`` (:func:`kneereg.verify.calibration_for`):
            ``"auto"`` the shipped one when fitted for this model (a model without one --
            a new or fine-tuned model -- never reports ``success``), a path, or None (no
            verification: ``success`` keeps the global solve's consensus rules).
        min_p: with a calibration, ``success`` needs ``p_success >= min_p`` (None: the
            calibration's own threshold).
        check_side: the side check (:func:`kneereg.verify.check_side`): each CT is also
            prepared mirrored left-right and each refined registration that verifies is
            repeated with the mirror, which must fit the images less well -- a CT of the
            other knee is refused, at about twice the time. Registrations with bones
            ``placed`` (the knee path's bones after the femur) are not checked. None (the
            default): on where the calibration was fitted on side-checked registrations
            (it vouches for no other kind), else off.
            Likewise the schedule settings of :data:`CALIBRATED_SCHEDULE`
            (``merge_mm``, ``others_flexion_deg``; :class:`~kneereg.options.ScheduleOptions`)
            are the calibration's (its ``meta``) unless given: its features were
            measured with them, and it vouches for no registration made otherwise.
        **options: any field of the three option classes, laid over them
            (``Registrar(path, refine=True, hypotheses=1, n_points=2048)``).

    Example::

        >>> reg = Registrar("python/kneereg/assets/models/femur.pt")  # doctest: +SKIP
        >>> ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
        >>> out = reg.register([drr], [Projector()], ct)
    """

    def __init__(
        self,
        model: CorrespondenceModel | str | os.PathLike,
        match: MatchOptions | None = None,
        solve: SolveOptions | None = None,
        schedule: ScheduleOptions | None = None,
        cache_dir: str | os.PathLike | None = None,
        seed: int = 0,
        device: str = "cpu",
        threads: int | None = 1,
        verification: str | os.PathLike | None = "auto",
        min_p: float | None = None,
        check_side: bool | None = None,
        **options: Any,
    ) -> None:
        self.match_options, self.solve_options, self.schedule_options = split_options(match, solve, schedule, options)
        if not isinstance(model, CorrespondenceModel):
            model = CorrespondenceModel.load(model, map_location=device)
        self.model = model.eval().to(device)
        self.device = device
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.seed = int(seed)
        self.threads = threads
        self._memory: dict[str, PreparedCT] = {}
        self._preparing_mirror = False
        cfg = self.model.config
        self.model_id = model_id(self.model)
        from .verify import VerifyOptions, calibration_for

        # "auto" or a file: a model without a calibration never claims success
        self.calibration = calibration_for(verification, cfg.bone, self.model_id)
        if check_side is None:  # as the calibration was fitted: it vouches only for registrations made like its rows
            check_side = self.calibration is not None and bool(self.calibration.meta.get("side_checked"))
        self.verify_options = VerifyOptions(min_p=min_p, require_calibration=verification is not None, check_side=bool(check_side))
        meta = {} if self.calibration is None else self.calibration.meta
        for name, parse in CALIBRATED_SCHEDULE.items():  # registered as the calibration's rows were
            if meta.get(name) is not None and name not in options and schedule is None:
                self.schedule_options = replace(self.schedule_options, **{name: parse(meta[name])})
        self.verify_options = replace(self.verify_options, merge_mm=self.schedule_options.merge_mm)
        # registrations with other bones placed (the knee path) have their own calibration where one ships
        self.placed_calibration = calibration_for(verification, f"{cfg.bone}-knee", self.model_id) if verification == "auto" else None

    @contextlib.contextmanager
    def _torch_threads(self) -> Iterator[None]:
        if self.threads is None:
            yield
            return
        old = torch.get_num_threads()
        torch.set_num_threads(self.threads)
        try:
            yield
        finally:
            torch.set_num_threads(old)

    @property
    def bone_name(self) -> str:
        return str(self.model.config.bone)

    # -- CT side ---------------------------------------------------------------
    def prepare_arrays(
        self,
        hu: np.ndarray,
        labels: np.ndarray,
        spacing: Sequence[float] | float,
        origin: Sequence[float] | np.ndarray | None,
        bone: str | int | None = None,
        label_values: dict[str, int] | None = None,
    ) -> PreparedCT:
        """Prepare a CT (HU) and its label map: crop the bone, embed it once, cache.
        With the side check (``check_side``) the CT mirrored left-right (its first,
        RAS x axis reversed) is prepared too, as ``mirror``."""
        bone = self.bone_name if bone is None else bone
        name = bone if isinstance(bone, str) else None
        if name is not None and name != self.bone_name:
            raise ValueError(f"bone: this model was trained for {self.bone_name!r}, asked to register {name!r}")
        key = _hash_arrays(np.asarray(hu), np.asarray(labels), np.asarray(spacing, float), None if origin is None else np.asarray(origin, float), bone, label_values, self.model_id, self.match_options.n_points, self.seed)
        if key in self._memory:
            return self._with_mirror(self._memory[key], hu, labels, spacing, origin, bone, label_values)
        path = None if self.cache_dir is None else self.cache_dir / f"{key}.npz"
        if path is not None and path.is_file():
            cfg = self.model.config
            sample = prepare_bone(hu, labels, spacing, origin, bone, grid_size=cfg.grid_size, grid_spacing=cfg.grid_spacing, units="hu", label_values=label_values)
            with np.load(path) as z:
                prepared = PreparedCT(sample, z["points"], z["features"], key)
        else:
            with self._torch_threads():
                sample, feat = self.model.prepare_ct(hu, labels, spacing, origin, bone, label_values)  # feat (1, d, G, G, G)
            points = sample_points(sample.volume, self.match_options.n_points, seed=self.seed)
            with torch.no_grad(), self._torch_threads():
                f = self.model.point_features(feat, torch.from_numpy(points)[None].to(self.device))[0]  # (N, d)
            prepared = PreparedCT(sample, points, f.cpu().numpy().astype(np.float32), key)
            if path is not None:
                from .io.atomic import atomic_path

                with atomic_path(path, suffix=".npz") as tmp:
                    np.savez(tmp, points=prepared.points, features=prepared.features)
        if self.schedule_options.refine_volume == "tissue":
            from .data.bone import group_mates, other_bones, tissue_context

            # "posture": a rigid knee, the other bones inside the context, moving with this one
            mates = group_mates(sample.labels, label_values) if self.schedule_options.group_mates else ()
            prepared.context = tissue_context(hu, labels, spacing, origin, sample, voxel_mm=self.schedule_options.context_voxel_mm,
                                              keep_other_bones=self.schedule_options.other_bones == "posture", rigid_with=mates)
            if self.schedule_options.other_bones == "refine":
                prepared.others = other_bones(hu, labels, spacing, origin, sample, label_values=label_values)
                if prepared.others and self.schedule_options.others_flexion_deg:
                    prepared.femur_frame = femur_frame_of(labels, spacing, origin, label_values, to=np.linalg.inv(sample.bone_to_ct()))
        self._memory[key] = prepared
        return self._with_mirror(prepared, hu, labels, spacing, origin, bone, label_values)

    def _with_mirror(self, prepared: PreparedCT, hu: np.ndarray, labels: np.ndarray, *grid: Any) -> PreparedCT:
        """``prepared`` with its mirror (the same CT reversed along x) when the side check is on."""
        if self.verify_options.check_side and prepared.mirror is None and not self._preparing_mirror:
            self._preparing_mirror = True  # the mirror's own mirror is this CT: not prepared again
            try:
                prepared.mirror = self.prepare_arrays(np.ascontiguousarray(np.asarray(hu)[::-1]), np.ascontiguousarray(np.asarray(labels)[::-1]), *grid)
            finally:
                self._preparing_mirror = False
        return prepared

    # -- image side --------------------------------------------------------------
    def register(
        self,
        images: Sequence[np.ndarray],
        projectors: Sequence[Projector],
        ct: PreparedCT,
        view_poses: Sequence[np.ndarray] | None = None,
        refine: bool | None = None,
        starts: Sequence[Pose] | None = None,
        seed: Seed | None = None,
        placed: Mapping[str, Pose] | None = None,
        tissue_with: str | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> Registration:
        """Register ``ct`` to one or more radiographs.

        Args:
            images: ``(H, W)`` radiographs (brighter = more attenuation).
            projectors: one per image.
            view_poses: for ``k`` views, ``k - 1`` (4, 4) maps from the first view's
                camera frame to each further view's camera frame.
            refine: override the registrar's ``refine`` setting for this call.
            starts: with refinement, more poses (prepared bone frame -> first camera)
                refined as hypotheses beside the global solve's, competing the same
                way -- e.g. the knee registration's flexion starts from a verified
                femur (:mod:`kneereg.knee`).
            seed: track from the previous frame (:class:`~kneereg.outcome.Seed`,
                :mod:`kneereg.track`): no init-free search (global solve, view
                hypotheses, spins); only the seed's pose is refined, the other bones
                start from the seed's placements, its display map is reused. The
                matches are still computed, for the verification. Needs refinement;
                not with ``starts``.
            placed: other bones already registered, ``{bone: pose}`` (CT world ->
                first camera, as :attr:`Registration.pose_ct`): the groups of
                ``ct.others`` they lead are rendered there in every refinement pass
                instead of being placed by this registration (:mod:`kneereg.knee`
                registers the femur first, then the bones beside it). Such a
                registration is verified by the bone's knee calibration
                (``assets/verification/<bone>-knee.json``) where one ships.
            tissue_with: a bone of ``placed`` whose pose the soft-tissue context takes
                instead of this bone's: the patella is a small bone inside the thigh's
                tissue, which a context moving with the patella misplaces as the knee
                flexes (:class:`kneereg.knee.KneeOptions`).
            progress: called with a line of text when the global solve is done and
                the refinement starts (a refined registration takes seconds to a minute).
        """
        if isinstance(images, np.ndarray) and images.ndim == 2:
            images = [images]
        if isinstance(projectors, Projector):
            projectors = [projectors]
        if len(images) != len(projectors) or not images:
            raise ValueError(f"images and projectors: expected one projector per image, got {len(images)} and {len(projectors)}")
        use_refine = self.schedule_options.refine if refine is None else refine
        search = seed is None
        n_levels = _refine_levels(self.schedule_options.refine_options)
        if seed is not None:
            if not isinstance(seed, Seed):
                raise TypeError(f"seed: expected a kneereg.outcome.Seed, got {type(seed).__name__}")
            if not use_refine or starts:
                raise ValueError("seed: tracking refines the seed alone: expected refine=True and no starts")
            if seed.first_level >= n_levels:
                raise ValueError(f"seed.first_level: expected < {n_levels} (the refinement's pyramid levels), got {seed.first_level}")
            starts = [seed.pose]
        rel = [np.eye(4)] + [Pose.from_matrix(v).matrix for v in (view_poses or [])]
        if len(rel) != len(images):
            raise ValueError(f"view_poses: expected {len(images) - 1} relative poses for {len(images)} views, got {len(rel) - 1}")
        known, others = self._known_others(ct, placed)
        others_starts = self._others_flexion(ct, others) if seed is None else None
        if tissue_with is not None and tissue_with not in (placed or {}):
            raise ValueError(f"tissue_with: expected a bone of placed ({sorted(placed or {})}), got {tissue_with!r}")
        for i, img in enumerate(images):
            a = np.asarray(img, dtype=np.float64)
            if a.size and a.std() <= 1e-6 * (np.abs(a).mean() + 1e-12):
                return Registration(False, f"image {i} is flat (no contrast): nothing to match", None, None, None, None, None, [], [], {})
        t0 = time.perf_counter()
        matches = [self.match(img, pr, ct) for img, pr in zip(images, projectors)]
        t1 = time.perf_counter()
        timings = {"embed_match_ms": (t1 - t0) * 1e3}
        n = [len(m["uv"]) for m in matches]
        if sum(n) < 6:
            return Registration(False, f"too few confident matches ({sum(n)}; need >= 6)", None, None, None, None, None, [np.zeros(k, bool) for k in n], matches, timings)
        keep = [np.ones(k, bool) for k in n]
        candidates: list[Registration] = []
        first_failure: Registration | None = None
        for _ in range((self.schedule_options.hypotheses if use_refine else 1) if search else 0):
            cand = self._solve(matches, projectors, rel, keep)
            if not cand.success:
                first_failure = first_failure or cand
                break
            candidates.append(cand)
            # the next hypothesis: the best consensus among the matches no earlier one explains
            keep = [k & ~i for k, i in zip(keep, cand.inliers)]
        views_of: list[int | None] = [None] * len(candidates)
        sources = ["global"] * len(candidates)  # where each hypothesis came from (reported with it)
        repeats: list[tuple[int, Registration]] = []  # view solves that repeat a joint hypothesis: the second look's
        if search and use_refine and candidates and self.schedule_options.view_hypotheses and len(images) > 1:
            for v, cand in self._view_hypotheses(matches, projectors, rel, candidates, repeats):
                candidates.append(cand)
                views_of.append(v)
                sources.append("view")
        if use_refine:
            for st in starts or ():
                candidates.append(Registration(True, "ok (start)" if search else "ok (tracked)", st, None, None, None, None, [np.zeros(k, bool) for k in n], matches, {}))
                views_of.append(None)
                sources.append("start" if search else "seed")
        spins: list[float] = [0.0] * len(candidates)
        finished, screen, coarse = list(range(len(candidates))), False, None  # (the refinement sets them)
        merged_into: dict[int, int] = {}
        timings["pnp_ms"] = (time.perf_counter() - t1) * 1e3
        if not candidates:
            assert first_failure is not None
            first_failure.timings_ms = timings
            return first_failure
        if use_refine:
            n_spin = len(self.schedule_options.spin_deg) if self.schedule_options.spin_deg and search else 0
            if progress is not None:
                progress(f"{self.bone_name}: global solve done in {(time.perf_counter() - t0):.1f} s; refining {len(candidates)} hypothesis(es)"
                         + (f" and {n_spin} spin(s)" if n_spin else "") + " ...")
            t = time.perf_counter()
            carrier = None if tissue_with is None else placed[tissue_with]  # type: ignore[index]
            if carrier is None and seed is not None and seed.hold_tissue:  # the tissue held where the seed puts it
                carrier = Pose.from_matrix(seed.pose.matrix @ ct.bone.ct_to_bone)
            vol, known = self._tissue_moved(ct, known, carrier)
            n_hyp = len(candidates) + n_spin
            so = self.schedule_options
            screen = n_levels > 1 and ((so.finish is not None and n_hyp > so.finish) or (so.merge_mm is not None and n_hyp > 1))
            coarse = (0, n_levels - 1) if screen else None
            baselines = [c.pose for c in candidates]  # what each hypothesis's refinement must beat
            axis = _long_axis(ct.points)
            if seed is not None:
                coarse = (seed.first_level, n_levels) if seed.first_level else None
            for c, v in zip(candidates, views_of):
                if v is not None:
                    self._refine_in_view(c, v, ct.points, images, projectors, vol, rel, level_range=coarse, fixed=known)
                if seed is None or seed.display_gamma is None or not self._last_pass_runs(others):  # a known display map: straight to the last pass
                    self._refine(c, images, projectors, vol, rel, level_range=coarse, fixed=known, options=dict(seed.refine_options) if seed is not None else None)
            if self.schedule_options.spin_deg and search:
                base = candidates[0]
                assert base.pose is not None
                for deg in self.schedule_options.spin_deg:
                    # the refined best consensus turned about the long axis through the
                    # bone centroid (the prepared frame's origin), refined again
                    # (no PnP covariance: the turned pose is not the PnP solution)
                    spun = replace(base, pose=_spun(base.pose, axis, deg), refinement=None,
                                   covariance=None, std_rotation_deg=None, std_translation_mm=None, pnp=None, timings_ms={})
                    baselines.append(spun.pose)
                    self._refine(spun, images, projectors, vol, rel, level_range=coarse, fixed=known)
                    candidates.append(spun)
                    spins.append(deg)
                    views_of.append(None)
                    sources.append("spin")
            finished = list(range(len(candidates)))
            if screen:
                # finish the best consensus and the most similar others at full resolution
                # (one of each group the screen merged), each compared with (and falling
                # back to) its own start
                coarse_sims = [self._rank(c, ct.points, projectors, rel) for c in candidates]
                finished, merged_into = _to_finish(candidates, coarse_sims, ct.points, so.finish, so.merge_mm)
                for i in finished:
                    c, screened = candidates[i], candidates[i].refinement
                    self._refine(c, images, projectors, vol, rel, level_range=(n_levels - 1, n_levels), baseline=baselines[i], fixed=known)
                    assert c.refinement is not None
                    c.refinement["screen"] = screened
        # what the hypotheses compete on, before the last pass changes the winner's record
        sims = [self._rank(c, ct.points, projectors, rel) if i in finished else float("-inf") for i, c in enumerate(candidates)]

        def choose() -> Registration:
            # another hypothesis replaces the best consensus only if it is clearly more
            # similar: on a near-symmetric bone (patella) two unconverged poses score alike
            if len(candidates) == 1:
                return candidates[0]
            chosen = _pick(sims, self.schedule_options.hypothesis_margin)
            pick = candidates[chosen]
            pick.hypotheses = [
                {"chosen": j == chosen, "source": sources[j], "similarity": v if np.isfinite(v) else None, "inliers": int(sum(int(i.sum()) for i in c.inliers)), "success": c.success, "reason": c.reason,
                 "spin_deg": a, "view": views_of[j], "finished": j in finished, "merged_into": merged_into.get(j), "screen_similarity": _verified_similarity(c, screen=True) if screen else None,
                 "in_view": in_view_share(c.pose, ct.points, projectors, rel) if c.pose is not None else None,
                 "pose_ct": (c.pose.matrix @ ct.bone.ct_to_bone).tolist() if c.pose is not None else None}
                for j, (c, v, a) in enumerate(zip(candidates, sims, spins))
            ]
            return pick

        calibration = (self.placed_calibration or self.calibration) if placed else self.calibration

        def finish(r: Registration) -> None:
            # the last pass and the verification of the chosen hypothesis (in place)
            if use_refine:
                self._refine_linearized(r, images, projectors, vol, rel, others, seed, known, others_starts)
            if r.pose is not None:
                r.pose_ct = Pose.from_matrix(r.pose.matrix @ ct.bone.ct_to_bone)
            tv = time.perf_counter()
            verify(r, projectors, ct, rel, self.solve_options.threshold_px, calibration, self.verify_options, bone_only=self.schedule_options.refine_volume == "attenuation")
            timings["verify_ms"] = timings.get("verify_ms", 0.0) + (time.perf_counter() - tv) * 1e3

        out = choose()
        finish(out)
        if use_refine:
            timings["refine_ms"] = (time.perf_counter() - t) * 1e3 - timings["verify_ms"]
        if not out.success and repeats and calibration is not None:
            # Second look: a view whose own solve repeated a joint hypothesis was not
            # refined in that view first; when the registration does not verify, those
            # solves are refined as view hypotheses (that view, its spins, then all views)
            # and compete with the rest. The winner replaces the first answer only if it
            # verifies; otherwise the first answer and its reason stand.
            t = time.perf_counter()
            for v, cand in repeats:
                self._refine_in_view(cand, v, ct.points, images, projectors, vol, rel, level_range=coarse, fixed=known)
                self._refine(cand, images, projectors, vol, rel, level_range=None if screen else coarse, fixed=known)
                candidates.append(cand)
                views_of.append(v)
                sources.append("view (second look)")
                spins.append(0.0)
                finished.append(len(candidates) - 1)
                sims.append(self._rank(cand, ct.points, projectors, rel))
            second = choose()  # (lists the hypotheses on the one it picks only)
            if second is not out:
                finish(second)
                if second.success:
                    out = second
            timings["second_look_ms"] = (time.perf_counter() - t) * 1e3
        if self.verify_options.check_side and search and use_refine and not placed and out.success and ct.mirror is not None:
            # the mirror registered as any CT, init-free (without a mirror of its own: no check of the check)
            t = time.perf_counter()
            check_side(out, self.register(images, projectors, replace(ct.mirror, mirror=None), view_poses=view_poses, refine=True), self.bone_name)
            timings["side_check_ms"] = (time.perf_counter() - t) * 1e3
        out.timings_ms = timings
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return out
