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
import inspect
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch

from .data.bone import prepare_bone
from .geometry import Pose, Projector
from .hypotheses import GlobalSolve, _long_axis, _pick, _spun, _verified_similarity
from .labels import sample_points
from .matching import Matching
from .models.model import CorrespondenceModel
from .outcome import PreparedCT, Registration
from .schedule import (
    LAST_PASS_FINE_SIGMA,
    REFINE_DEFAULTS,
    SPIN_DEFAULTS,
    RefinementSchedule,
    _refine_levels,
)
from .verify import verify

__all__ = ["PreparedCT", "Registration", "Registrar", "default_model_path", "shipped_models", "model_id", "REFINE_DEFAULTS", "SPIN_DEFAULTS", "LAST_PASS_FINE_SIGMA"]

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
    """A model's fingerprint (its config and weights): what calibrations and atlases are tied to."""
    return _hash_arrays(repr(model.config), *[v.detach().cpu().numpy() for v in model.state_dict().values()])[:16]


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
        n_points: points sampled per CT (the 3-D side of the matching).
        min_confidence: foreground probability above which a pixel is matched.
        max_pixels: at most this many most-confident pixels per view.
        matching: ``"top1"`` (every pixel's best point) or ``"mutual"`` (keep a pixel
            only if its point's best pixel lies within ``mutual_radius_px`` of it: the
            transmission-aware mutual check; a ray has many points, so exact mutual
            nearest neighbours would discard true matches).
        mutual_radius_px: the radius (pixels) of the ``"mutual"`` check.
        threshold_px: RANSAC inlier threshold.
        ransac_iterations: RANSAC iterations per PnP solve.
        min_inlier_ratio, min_distinct_points: a solve counts as a success only if at
            least this share of matches are inliers and the inliers hold this many
            distinct CT points. Matches that collapse onto a few points (an untrained
            or out-of-domain model) can give a large consensus for a wrong pose;
            this turns them into ``success=False`` instead of a confident wrong pose.
        refine: polish the global pose by intensity refinement (:mod:`kneereg.refine`);
            kept only when it improves the similarity (the reason is reported).
        min_similarity: verification after refinement: if the best similarity reached
            (refined, or the global pose's when refinement was not kept) is below this,
            the registration is ``success=False`` -- the pose does not explain the
            image. ``None`` disables it. The scale depends on the images: a bone-only
            DRR against its own volume scores ~1 at the truth; a radiograph of the
            whole knee against ``"contrast"`` scores lower.
        hypotheses: with refinement, up to this many global poses are refined -- the
            best consensus, then the best among the matches no earlier pose explains
            (a mirrored or rotated femur often wins the first vote) -- and the one with
            the best consensus is returned unless another reaches a similarity higher by
            more than ``hypothesis_margin`` (``Registration.hypotheses`` lists all).
        hypothesis_margin: how much more similar another hypothesis must be to replace
            the best consensus (near-symmetric bones score unconverged poses alike).
        spin_deg: with refinement, the best consensus is also refined from copies of
            itself turned by these angles about the bone's long axis (the principal
            axis of its points, through its centroid), competing like the other
            hypotheses: the global poses err mostly by a turn about the shaft
            (measurements: docs/registration.md). ``()`` or None turns it off; each
            spin costs one refinement. ``refine_from`` (a user's start) does not spin.
        display_gamma: the radiograph's display map, ``image ~ attenuation **
            gamma``, undone (:func:`kneereg.refine.linearize_display`) before the chosen
            pose is refined once more: it bends the bone's edge profiles, which local
            gradient NCC cannot follow. ``"auto"`` (default) estimates it at the refined
            pose for radiographs (``refine_volume="tissue"``;
            :func:`kneereg.refine.estimate_display_gamma`) and leaves bone-only DRRs
            alone; a number is used as given; None skips it. Costs one refinement
            (measurements: docs/registration.md).
        refine_volume: what the refinement renders. ``"tissue"`` (default, for
            radiographs): the bone's contrast over soft tissue plus the CT's soft tissue
            around it (:func:`kneereg.data.bone.tissue_context`; the other bones left
            out, since they move on their own) -- the soft tissue is most of what a
            bone-only DRR does not explain in a radiograph. ``"contrast"``: the bone's
            contrast alone. ``"attenuation"``: the bone's attenuation (bone-only DRRs).
            (Measurements: docs/registration.md.)
        refine_options: keyword arguments for :func:`kneereg.refine.refine_pose`
            (``similarity``, ``local_sigma``, ``levels``, ``max_iters``, ...), laid over
            :data:`REFINE_DEFAULTS` (local gradient NCC: see there why). For
            radiographs pass the detector's blur, ``{"psf_px": sigma}`` (a calibrated
            Gaussian sigma in pixels; ``kneereg register --psf-px``): an unmodelled
            blur costs success (measurements: docs/registration.md).
        cache_dir: where CT features are cached (``None``: memory only).
        seed: point sampling and RANSAC seed.
        device: torch device of the model (``"cpu"``, ``"cuda"``, ...).
        threads: torch CPU threads for the encoders during registration (restored
            afterwards; None leaves torch's setting). Default 1: the networks are small,
            and under other load torch's intra-op threads spin against it
            (measurements: docs/registration.md).
        context_voxel_mm: the soft-tissue context's voxels are block-averaged towards
            this size when the CT is finer (:func:`kneereg.data.bone.tissue_context`);
            None keeps the CT's. Coarser renders faster (the context holds most of the
            rendered voxels) but loses what the radiograph shows (measurements:
            docs/registration.md).
        finish: with refinement, screen every hypothesis on the coarse pyramid levels
            (all but the last) and refine only the best consensus and the ``finish - 1``
            most similar others at full resolution (each still compared with, and
            falling back to, its own start); the rest do not compete. None (default)
            refines every hypothesis on all levels. ``finish=2`` is ~35% faster and a
            little less precise (measurements: docs/registration.md).
        other_bones: radiographs (``refine_volume="tissue"``) show the CT's other bones
            too (:func:`kneereg.data.bone.other_bones`: tibia + fibula as one rigid
            group, the patella, the femur), which the tissue context replaces by water.
            ``"refine"`` (default): after the hypotheses are chosen, each group is placed
            by its own refinement from the CT's posture relative to the chosen pose (this
            bone, its context and the other groups held fixed; a group whose
            refinement does not improve stays at the posture), and the last pass
            renders them there (``refine_pose(fixed=...)``); the report lists each
            group's move (``refinement["other_bones"]``). ``"posture"``: they move with
            this bone at the CT's posture -- right only for a knee held exactly as in
            the CT. None: left out. The other bones were the largest remaining
            mismatch; costs ~0.3-0.7 s (measurements: docs/registration.md).
        last_pass_options: :func:`~kneereg.refine.refine_pose` options for the last
            pass (on the linearised radiograph, other bones placed), laid over
            ``refine_options``. By default that pass widens the finest level's local
            window to :data:`LAST_PASS_FINE_SIGMA` (3 px, from 1.5): with the display
            map undone and the other bones in the DRR little unmodelled structure is
            left, and a wider window averages more noise (measurements:
            docs/registration.md).
        view_hypotheses: with refinement and several views, each view's own best
            consensus (a one-view solve, mapped to the first view's frame) competes as
            a hypothesis too, unless it repeats one already there (5 deg / 10 mm). It is
            first registered on its own view as a one-view registration would be (with
            its spins), since its depth is loose by tens of mm, then refined on all
            views. The joint solve can be outvoted by one view's wrong but
            self-consistent matches while the other view alone finds the bone.
            Costs up to ``1 + len(spin_deg)`` one-view refinements on the coarse
            levels and one joint refinement per view (measurements:
            docs/registration.md).
        verification: the calibration of ``p_success`` (:func:`kneereg.verify.calibration_for`):
            ``"auto"`` the shipped one when fitted for this model, a path, or None.
        min_p: with a calibration, ``success`` needs ``p_success >= min_p`` (None: the
            calibration's own threshold).

    Example::

        >>> reg = Registrar("python/kneereg/assets/models/femur.pt")  # doctest: +SKIP
        >>> ct = reg.prepare_arrays(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
        >>> out = reg.register([drr], [Projector()], ct)
    """

    def __init__(
        self,
        model: CorrespondenceModel | str | os.PathLike,
        n_points: int = 4096,
        min_confidence: float = 0.5,
        max_pixels: int = 3000,
        matching: str = "top1",
        mutual_radius_px: float = 2.0,
        threshold_px: float = 3.0,
        ransac_iterations: int = 2000,
        min_inlier_ratio: float = 0.05,
        min_distinct_points: int = 24,
        refine: bool = False,
        refine_volume: str = "tissue",
        refine_options: dict | None = None,
        min_similarity: float | None = None,
        hypotheses: int = 3,
        hypothesis_margin: float = 0.02,
        spin_deg: Sequence[float] | None = SPIN_DEFAULTS,
        display_gamma: float | str | None = "auto",
        cache_dir: str | os.PathLike | None = None,
        seed: int = 0,
        device: str = "cpu",
        threads: int | None = 1,
        context_voxel_mm: float | None = 1.5,
        finish: int | None = None,
        other_bones: str | None = "refine",
        last_pass_options: dict | None = None,
        view_hypotheses: bool = True,
        verification: str | os.PathLike | None = "auto",
        min_p: float | None = None,
    ) -> None:
        if not isinstance(model, CorrespondenceModel):
            model = CorrespondenceModel.load(model, map_location=device)
        if matching not in ("top1", "mutual"):
            raise ValueError(f"matching: expected 'top1' or 'mutual', got {matching!r}")
        if n_points <= 0 or max_pixels <= 0:
            raise ValueError(f"n_points and max_pixels: expected > 0, got {n_points}, {max_pixels}")
        if not 0.0 <= min_confidence < 1.0:
            raise ValueError(f"min_confidence: expected a probability in [0, 1), got {min_confidence}")
        self.model = model.eval().to(device)
        self.device = device
        self.n_points = int(n_points)
        self.min_confidence = float(min_confidence)
        self.max_pixels = int(max_pixels)
        self.matching = matching
        self.mutual_radius_px = float(mutual_radius_px)
        self.threshold_px = float(threshold_px)
        self.ransac_iterations = int(ransac_iterations)
        self.min_inlier_ratio = float(min_inlier_ratio)
        self.min_distinct_points = int(min_distinct_points)
        if refine_volume not in ("contrast", "attenuation", "tissue"):
            raise ValueError(f"refine_volume: expected 'contrast', 'attenuation' or 'tissue', got {refine_volume!r}")
        self.refine = bool(refine)
        self.refine_volume = refine_volume
        self.refine_options = {**REFINE_DEFAULTS, **(refine_options or {})}
        from .refine import _check_psf, refine_pose

        own = {"images", "volume", "init_pose", "projectors", "view_poses", "context"}
        bad = own & set(self.refine_options)
        if bad:
            raise ValueError(f"refine_options: {sorted(bad)} are set by the registrar, not options")
        unknown = set(self.refine_options) - set(inspect.signature(refine_pose).parameters)
        if unknown:
            raise ValueError(f"refine_options: unknown {sorted(unknown)}; expected keyword arguments of kneereg.refine.refine_pose")
        _check_psf(self.refine_options.get("psf_px", 0.0))  # fail before any CT work, with refine_pose's message
        if min_similarity is not None and not -1.0 <= float(min_similarity) <= 1.0:
            raise ValueError(f"min_similarity: expected None or a similarity in [-1, 1], got {min_similarity}")
        self.min_similarity = None if min_similarity is None else float(min_similarity)
        if int(hypotheses) < 1:
            raise ValueError(f"hypotheses: expected >= 1, got {hypotheses}")
        self.hypotheses = int(hypotheses)
        self.hypothesis_margin = float(hypothesis_margin)
        self.spin_deg = tuple(float(a) for a in (spin_deg or ()))
        if not (display_gamma is None or display_gamma == "auto" or (isinstance(display_gamma, (int, float)) and np.isfinite(display_gamma) and display_gamma > 0)):
            raise ValueError(f"display_gamma: expected 'auto', None or an exponent > 0, got {display_gamma!r}")
        self.display_gamma = display_gamma
        if context_voxel_mm is not None and not (np.isfinite(context_voxel_mm) and context_voxel_mm > 0):
            raise ValueError(f"context_voxel_mm: expected None or a voxel size > 0 (mm), got {context_voxel_mm!r}")
        self.context_voxel_mm = context_voxel_mm
        if finish is not None and not (isinstance(finish, (int, np.integer)) and finish >= 1):
            raise ValueError(f"finish: expected None or a number of hypotheses >= 1, got {finish!r}")
        self.finish = None if finish is None else int(finish)
        if other_bones not in (None, "refine", "posture"):
            raise ValueError(f"other_bones: expected 'refine', 'posture' or None, got {other_bones!r}")
        self.other_bones = other_bones
        self.last_pass_options = dict(last_pass_options or {})
        self.view_hypotheses = bool(view_hypotheses)
        if not all(np.isfinite(self.spin_deg)):
            raise ValueError(f"spin_deg: expected finite angles in degrees, got {spin_deg!r}")
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.seed = int(seed)
        self.threads = threads
        self._memory: dict[str, PreparedCT] = {}
        cfg = self.model.config
        self.model_id = model_id(self.model)
        from .verify import VerifyOptions, calibration_for

        self.verify_options = VerifyOptions(min_p=min_p)
        self.calibration = calibration_for(verification, cfg.bone, self.model_id)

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
        """Prepare a CT (HU) and its label map: crop the bone, embed it once, cache."""
        bone = self.bone_name if bone is None else bone
        name = bone if isinstance(bone, str) else None
        if name is not None and name != self.bone_name:
            raise ValueError(f"bone: this model was trained for {self.bone_name!r}, asked to register {name!r}")
        key = _hash_arrays(np.asarray(hu), np.asarray(labels), np.asarray(spacing, float), None if origin is None else np.asarray(origin, float), bone, label_values, self.model_id, self.n_points, self.seed)
        if key in self._memory:
            return self._memory[key]
        path = None if self.cache_dir is None else self.cache_dir / f"{key}.npz"
        cfg = self.model.config
        sample = prepare_bone(hu, labels, spacing, origin, bone, grid_size=cfg.grid_size, grid_spacing=cfg.grid_spacing, units="hu", label_values=label_values)
        if path is not None and path.is_file():
            with np.load(path) as z:
                prepared = PreparedCT(sample, z["points"], z["features"], key)
        else:
            points = sample_points(sample.volume, self.n_points, seed=self.seed)
            with torch.no_grad(), self._torch_threads():
                grid = torch.from_numpy(sample.grid)[None, None].to(self.device)  # (1, 1, G, G, G)
                feat = self.model.encode_volume(grid)  # (1, d, G, G, G)
                f = self.model.point_features(feat, torch.from_numpy(points)[None].to(self.device))[0]  # (N, d)
            prepared = PreparedCT(sample, points, f.cpu().numpy().astype(np.float32), key)
            if path is not None:
                from .io.atomic import atomic_path

                with atomic_path(path, suffix=".npz") as tmp:
                    np.savez(tmp, points=prepared.points, features=prepared.features)
        if self.refine_volume == "tissue":
            from .data.bone import other_bones, tissue_context

            # "posture": a rigid knee, the other bones inside the context, moving with this one
            prepared.context = tissue_context(hu, labels, spacing, origin, sample, voxel_mm=self.context_voxel_mm, keep_other_bones=self.other_bones == "posture")
            if self.other_bones == "refine":
                prepared.others = other_bones(hu, labels, spacing, origin, sample, label_values=label_values)
        self._memory[key] = prepared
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
        search: bool = True,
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
            search: ``False`` skips the init-free search (global solve, view
                hypotheses, spins) and refines only ``starts`` -- tracking from the
                previous frame's pose (:mod:`kneereg.track`); the matches are still
                computed, for the verification.
        """
        if isinstance(images, np.ndarray) and images.ndim == 2:
            images = [images]
        if isinstance(projectors, Projector):
            projectors = [projectors]
        if len(images) != len(projectors) or not images:
            raise ValueError(f"images and projectors: expected one projector per image, got {len(images)} and {len(projectors)}")
        use_refine = self.refine if refine is None else refine
        if not search and not (use_refine and starts):
            raise ValueError("search=False: expected refinement (refine=True) and at least one start pose")
        rel = [np.eye(4)] + [Pose.from_matrix(v).matrix for v in (view_poses or [])]
        if len(rel) != len(images):
            raise ValueError(f"view_poses: expected {len(images) - 1} relative poses for {len(images)} views, got {len(rel) - 1}")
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
        for _ in range((self.hypotheses if use_refine else 1) if search else 0):
            cand = self._solve(matches, projectors, rel, keep)
            if not cand.success:
                first_failure = first_failure or cand
                break
            candidates.append(cand)
            # the next hypothesis: the best consensus among the matches no earlier one explains
            keep = [k & ~i for k, i in zip(keep, cand.inliers)]
        views_of: list[int | None] = [None] * len(candidates)
        if search and use_refine and candidates and self.view_hypotheses and len(images) > 1:
            for v, cand in self._view_hypotheses(matches, projectors, rel, candidates):
                candidates.append(cand)
                views_of.append(v)
        if use_refine:
            for st in starts or ():
                candidates.append(Registration(True, "ok (start)", st, None, None, None, None, [np.zeros(k, bool) for k in n], matches, {}))
                views_of.append(None)
        spins: list[float] = [0.0] * len(candidates)
        timings["pnp_ms"] = (time.perf_counter() - t1) * 1e3
        if not candidates:
            assert first_failure is not None
            first_failure.timings_ms = timings
            return first_failure
        if use_refine:
            t = time.perf_counter()
            vol = self._refine_volume(ct)
            n_levels = _refine_levels(self.refine_options)
            n_hyp = len(candidates) + (len(self.spin_deg) if self.spin_deg and search else 0)
            screen = self.finish is not None and n_levels > 1 and n_hyp > self.finish
            coarse = (0, n_levels - 1) if screen else None
            baselines = [c.pose for c in candidates]  # what each hypothesis's refinement must beat
            axis = _long_axis(ct.points)
            for c, v in zip(candidates, views_of):
                if v is not None:
                    self._refine_in_view(c, v, axis, images, projectors, vol, rel, level_range=coarse)
                self._refine(c, images, projectors, vol, rel, level_range=coarse)
            if self.spin_deg and search:
                base = candidates[0]
                assert base.pose is not None
                for deg in self.spin_deg:
                    # the refined best consensus turned about the long axis through the
                    # bone centroid (the prepared frame's origin), refined again
                    # (no PnP covariance: the turned pose is not the PnP solution)
                    spun = replace(base, pose=_spun(base.pose, axis, deg), refinement=None,
                                   covariance=None, std_rotation_deg=None, std_translation_mm=None, pnp=None, timings_ms={})
                    baselines.append(spun.pose)
                    self._refine(spun, images, projectors, vol, rel, level_range=coarse)
                    candidates.append(spun)
                    spins.append(deg)
                    views_of.append(None)
            finished = list(range(len(candidates)))
            if screen:
                # finish the best consensus and the most similar others at full resolution,
                # each compared with (and falling back to) its own start
                assert self.finish is not None
                coarse_sims = [_verified_similarity(c) for c in candidates]
                rest = sorted(range(1, len(candidates)), key=lambda i: -coarse_sims[i])
                finished = [0] + rest[: self.finish - 1]
                for i in finished:
                    c, screened = candidates[i], candidates[i].refinement
                    self._refine(c, images, projectors, vol, rel, level_range=(n_levels - 1, n_levels), baseline=baselines[i])
                    assert c.refinement is not None
                    c.refinement["screen"] = screened
        out = candidates[0]
        if len(candidates) > 1:
            # another hypothesis replaces the best consensus only if it is clearly more
            # similar: on a near-symmetric bone (patella) two unconverged poses score alike
            sims = [_verified_similarity(c) if i in finished else float("-inf") for i, c in enumerate(candidates)]
            chosen = _pick(sims, self.hypothesis_margin)
            out = candidates[chosen]
            out.hypotheses = [
                {"chosen": j == chosen, "similarity": v if np.isfinite(v) else None, "inliers": int(sum(int(i.sum()) for i in c.inliers)), "success": c.success, "reason": c.reason,
                 "spin_deg": a, "view": views_of[j], "finished": j in finished, "screen_similarity": _verified_similarity(c, screen=True) if screen else None,
                 "pose_ct": (c.pose.matrix @ ct.bone.ct_to_bone).tolist() if c.pose is not None else None}
                for j, (c, v, a) in enumerate(zip(candidates, sims, spins))
            ]
        if use_refine:
            self._refine_linearized(out, images, projectors, vol, rel, self._placed_others(ct))
            timings["refine_ms"] = (time.perf_counter() - t) * 1e3
        out.timings_ms = timings
        if out.pose is not None:
            out.pose_ct = Pose.from_matrix(out.pose.matrix @ ct.bone.ct_to_bone)
        t = time.perf_counter()
        verify(out, projectors, ct, rel, self.threshold_px, self.calibration, self.verify_options, bone_only=self.refine_volume == "attenuation")
        timings["verify_ms"] = (time.perf_counter() - t) * 1e3
        timings["total_ms"] = (time.perf_counter() - t0) * 1e3
        return out
