"""On-the-fly DRR training samples: a worker-parallel, seeded ``IterableDataset``.

Every sample is a pure function of ``(seed, rank, sample index)``: the stream is
cut into batches, batch ``b`` is produced by worker ``b % num_workers`` and the
data loader delivers batches in order, so the data never depend on the number of
workers and a resumed run can restart the stream at any batch
(``start_batch``). Inside a batch, ``views_per_volume`` consecutive samples show
the same patient (one 3-D encoder pass serves them all) from independent poses.

A sample (a dict of tensors):

=============  ====================  =================================================
``volume``     (1, G, G, G) float32  the bone's attenuation on the model grid (1/mm)
``points``     (N, 3) float32        bone points, prepared frame (mm), density-sampled
``drr``        (1, H, W) float32     the (augmented) DRR, line integrals
``mask``       (1, H, W) float32     1 where the ray crosses the bone (clean render)
``indptr``     (H*W + 1,) int64      CSR positive sets: points of pixel p are
``indices``    (nnz,) int64          ``indices[indptr[p]:indptr[p+1]]``
``pixel``      (N,) int64            each point's pixel ``round(v)*W + round(u)``, -1 out
``uv``         (N, 2) float32        each point's projection (pixels)
``pose``       (4, 4) float64        prepared bone frame -> camera
``K``          (3, 3) float64        intrinsics
``patient``    () int64              index of the patient in the dataset's list
=============  ====================  =================================================

:func:`collate` stacks samples and concatenates the CSRs with offsets (rows
``b*H*W + p``, columns ``b*N + i``) and keeps one volume per distinct patient
(``volume`` ``(U, 1, G, G, G)`` + ``volume_index`` ``(B,)``).

Rendering is bone-only (the masked bone, ``render="bone"``) or the whole CT with
every tissue (``render="full"``, one labelled traversal gives the DRR and the bone
mask). Domain randomisation (:mod:`kneereg.data.augment`) touches only ``drr``.

Data-loader workers must be started with ``spawn``/``forkserver`` (see
:func:`make_loader`): the Rust core's thread pool does not survive ``fork()``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..geometry import Projector, sample_training_pose
from .augment import AugmentConfig, augment_image
from .patients import Patient, PatientSpec, cohort_patients, ensure_cached, load_patient_cache

if TYPE_CHECKING:
    from .posture import Posture

RENDERS = ("bone", "full")


@dataclass
class DataConfig:
    """Where patients come from and how samples are rendered (commented defaults)."""

    source: str = "phantom"  # phantom | cohort | synthetic (tiny analytic bones, tests)
    # for source=cohort: a folder of patient folders (ct.nii.gz, labels.nii.gz), or a list
    # of them -- the training mix (e.g. real subjects, shape-model samples, procedural
    # knees); patients are taken in list order, the last val_patients held out
    cohort_dir: str | tuple[str, ...] | None = None
    patients: int = 32  # patients used in all (phantom seeds first_seed.. / first cohort folders)
    val_patients: int = 4  # held out for evaluation: the last val_patients of the list
    first_seed: int = 1000  # phantom seed of patient 0
    cache_dir: str = "~/.cache/kneereg/bones"  # prepared patients (.npy, memory-mapped)
    phantom_spacing: float = 1.0  # mm, phantom CT voxel size
    soft_tissue: bool = True  # phantoms with muscle/fat/skin (used by render=full)
    margin_mm: float = 4.0  # empty margin around the cropped bone
    pool_size: int = 100_000  # density-sampled points cached per patient
    n_points: int = 2048  # N: points per sample (drawn from the pool without replacement)
    image_size: int = 128  # H = W, detector pixels
    pixel_spacing: float = 1.6  # mm at the detector
    sdd: float = 1000.0  # mm, source to detector
    sod: float = 700.0  # mm, source to bone centroid
    azimuth_deg: float = 90.0  # views sweep +-azimuth about the long axis (AP = 0)
    tilt_deg: float = 15.0  # out-of-axis tilt
    shift_mm: float = 20.0  # in-plane translation
    depth_jitter_mm: float = 50.0  # sod +- this
    render: str = "bone"  # bone: masked bone only | full: the whole CT (all tissue)
    # render=full, training stream: the share of views given as the bone's own line
    # integral instead (the bone-only DRR, from the same labelled traversal), so one
    # model serves both inputs
    p_bone_only: float = 0.0
    # render=full, training stream: the share of groups (one CT's views) whose other
    # bones are flexed away from the CT's posture by a uniform draw of articulate_deg
    # (degrees, the model's bone and the soft tissue held; kneereg.data.posture)
    p_articulate: float = 0.0
    articulate_deg: tuple[float, float] = (-20.0, 80.0)
    method: str = "siddon"  # siddon | trilinear
    views_per_volume: int = 2  # consecutive samples sharing one patient (batch_size % this == 0)
    num_workers: int = 2  # data-loader processes (0: in the training process)
    mask_threshold: float = 1e-4  # bone line integral above which a pixel is foreground
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def __post_init__(self) -> None:
        if isinstance(self.augment, dict):
            self.augment = AugmentConfig(**self.augment)
        if self.render not in RENDERS:
            raise ValueError(f"data.render must be one of {RENDERS}, got {self.render!r}")
        if not 0.0 <= self.p_bone_only <= 1.0:
            raise ValueError(f"data.p_bone_only must be a probability in [0, 1], got {self.p_bone_only!r}")
        if self.p_bone_only > 0 and self.render != "full":
            raise ValueError(f"data.p_bone_only needs render='full' (bone-only views are drawn from its traversal), got render={self.render!r}")
        if not 0.0 <= self.p_articulate <= 1.0:
            raise ValueError(f"data.p_articulate must be a probability in [0, 1], got {self.p_articulate!r}")
        if self.p_articulate > 0 and self.render != "full":
            raise ValueError(f"data.p_articulate needs render='full' (the other bones come from the whole CT), got render={self.render!r}")
        lo_hi = tuple(self.articulate_deg) if isinstance(self.articulate_deg, (list, tuple)) else ()
        if len(lo_hi) != 2 or not all(isinstance(d, (int, float)) and np.isfinite(d) for d in lo_hi) or not -90.0 <= lo_hi[0] <= lo_hi[1] <= 150.0:
            raise ValueError(f"data.articulate_deg must be [lo, hi] degrees with -90 <= lo <= hi <= 150, got {self.articulate_deg!r}")
        self.articulate_deg = (float(lo_hi[0]), float(lo_hi[1]))
        if self.source not in ("phantom", "cohort", "synthetic"):
            raise ValueError(f"data.source must be 'phantom', 'cohort' or 'synthetic', got {self.source!r}")
        if self.n_points <= 0:
            raise ValueError(f"data.n_points must be > 0, got {self.n_points!r}")
        if self.pool_size < self.n_points:
            raise ValueError(f"data.pool_size ({self.pool_size}) must be >= n_points ({self.n_points})")
        if self.patients < 1 or not 0 <= self.val_patients < self.patients:
            raise ValueError(f"need 0 <= data.val_patients ({self.val_patients}) < data.patients ({self.patients})")
        if self.views_per_volume < 1:
            raise ValueError(f"data.views_per_volume must be >= 1, got {self.views_per_volume!r}")

    def projector(self) -> Projector:
        return Projector(self.sdd, (self.pixel_spacing, self.pixel_spacing), (self.image_size, self.image_size))


def patient_ids(cfg: DataConfig) -> list[str]:
    """The ``cfg.patients`` patient ids, in a fixed order."""
    if cfg.source in ("phantom", "synthetic"):
        return [str(cfg.first_seed + i) for i in range(cfg.patients)]
    if cfg.cohort_dir is None:
        raise ValueError("data.cohort_dir is required for data.source='cohort'")
    if isinstance(cfg.cohort_dir, str):
        names = cohort_patients(cfg.cohort_dir)
    else:  # a mix: ids are the patient folders' paths
        names = [str(Path(d).expanduser() / n) for d in cfg.cohort_dir for n in cohort_patients(d)]
    if len(names) < cfg.patients:
        raise ValueError(f"data.patients={cfg.patients} but {cfg.cohort_dir} holds only {len(names)} patients")
    return names[: cfg.patients]


def _cohort_of(cfg: DataConfig, pid: str) -> tuple[str | None, str]:
    """(cohort folder, patient folder name) of a patient id."""
    if cfg.source != "cohort" or cfg.cohort_dir is None or isinstance(cfg.cohort_dir, str):
        return (cfg.cohort_dir if isinstance(cfg.cohort_dir, str) else None), pid
    path = Path(pid)
    return str(path.parent), path.name


def split_patients(cfg: DataConfig) -> dict[str, list[str]]:
    """``{"train": [...], "val": [...]}``: the last ``val_patients`` ids are held out."""
    ids = patient_ids(cfg)
    cut = len(ids) - cfg.val_patients
    return {"train": ids[:cut], "val": ids[cut:]}


def specs_for(cfg: DataConfig, ids: Sequence[str], bone: str, grid_size: int, grid_spacing: float) -> list[PatientSpec]:
    specs = []
    for pid in ids:
        cohort_dir, name = _cohort_of(cfg, pid)
        specs.append(PatientSpec(
            cfg.source,
            name,
            bone,
            grid_size,
            float(grid_spacing),
            cfg.margin_mm,
            cfg.phantom_spacing,
            cfg.soft_tissue,
            cfg.render == "full",
            cfg.pool_size,
            cohort_dir,
        ))
    return specs


class DrrDataset(IterableDataset):
    """Seeded, worker-parallel stream of DRR training samples (see the module doc).

    Args:
        patients: cache directories (memory-mapped in each worker) or in-memory
            :class:`~kneereg.data.patients.Patient` objects.
        cfg: rendering/pose/sampling settings.
        batch_size: the loader's batch size (work is split between workers by batch).
        seed: base seed; rank: this process's rank (a separate stream per rank).
        start_batch: first batch to produce (resume). num_batches: stop after this
            many (``None``: infinite).
        augment: apply ``cfg.augment`` (training) or not (evaluation).
        order: ``"random"`` (each group draws a patient) or ``"cycle"`` (group q
            shows patient ``q % P``; for evaluation).
    """

    def __init__(
        self,
        patients: Sequence[str | os.PathLike[str] | Patient],
        cfg: DataConfig,
        batch_size: int,
        seed: int = 0,
        rank: int = 0,
        start_batch: int = 0,
        num_batches: int | None = None,
        augment: bool = True,
        order: str = "random",
    ) -> None:
        super().__init__()
        if not patients:
            raise ValueError("DrrDataset needs at least one patient")
        if batch_size < 1 or batch_size % cfg.views_per_volume:
            raise ValueError(
                f"batch_size ({batch_size}) must be a positive multiple of views_per_volume ({cfg.views_per_volume})"
            )
        if order not in ("random", "cycle"):
            raise ValueError(f"order must be 'random' or 'cycle', got {order!r}")
        self.sources = [p if isinstance(p, Patient) else str(p) for p in patients]
        self.cfg = cfg
        self.batch_size = batch_size
        self.seed = int(seed)
        self.rank = int(rank)
        self.start_batch = int(start_batch)
        self.num_batches = num_batches
        self.augment = augment
        self.order = order
        self._patients: list[Patient] | None = None
        self._postures: dict[int, Posture] = {}  # patient index -> its re-posing (built on first use)
        #: set to a dict to accumulate seconds per stage (render, labels, augment, python)
        self.timings: dict[str, float] | None = None

    # -- patients are opened lazily, once per process --
    @property
    def patients(self) -> list[Patient]:
        if self._patients is None:
            self._patients = [p if isinstance(p, Patient) else load_patient_cache(Path(p)) for p in self.sources]
        return self._patients

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_patients"] = None if all(isinstance(s, str) for s in self.sources) else self._patients
        state["_postures"] = {}
        return state

    def __len__(self) -> int:
        if self.num_batches is None:
            raise TypeError("an infinite DrrDataset has no length")
        return self.num_batches * self.batch_size

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        b = self.start_batch + wid
        end = None if self.num_batches is None else self.start_batch + self.num_batches
        while end is None or b < end:
            yield from self.batch_samples(b)
            b += nw

    def batch_samples(self, b: int) -> list[dict[str, torch.Tensor]]:
        """The ``batch_size`` samples of batch ``b`` (deterministic)."""
        groups = self.batch_size // self.cfg.views_per_volume
        out: list[dict[str, torch.Tensor]] = []
        for j in range(groups):
            out.extend(self.group_samples(b * groups + j))
        return out

    def _posture(self, pi: int) -> Posture:
        """Patient ``pi``'s :class:`~kneereg.data.posture.Posture` (kept per process)."""
        if pi not in self._postures:
            from .posture import Posture

            self._postures[pi] = Posture(self.patients[pi])
        return self._postures[pi]

    def group_samples(self, q: int) -> list[dict[str, torch.Tensor]]:
        """The ``views_per_volume`` samples of group ``q``: one patient, independent poses."""
        from ..drr import render_drr, render_drr_labels
        from ..labels import positive_sets, project_points

        cfg = self.cfg
        tm = self.timings
        t0 = time.perf_counter()
        rng = np.random.default_rng([self.seed, self.rank, q, 0])
        pats = self.patients
        pi = q % len(pats) if self.order == "cycle" else int(rng.integers(len(pats)))
        pat = pats[pi]
        proj = cfg.projector()
        poses = [
            sample_training_pose(rng, cfg.sod, cfg.azimuth_deg, cfg.tilt_deg, cfg.shift_mm, cfg.depth_jitter_mm)
            for _ in range(cfg.views_per_volume)
        ]
        mats = np.stack([p.matrix for p in poses])  # (V, 4, 4)
        t1 = time.perf_counter()
        if cfg.render == "bone":
            clean = render_drr(pat.bone.volume, mats, proj, method=cfg.method)  # (V, H, W)
            bone_path = clean
        else:
            full = pat.bone.full
            if full is None or pat.bone.full_label_map is None:
                raise ValueError(f"patient {pat.patient}: render='full' needs a patient prepared with keep_full")
            labs = list(pat.render_labels)
            chans = render_drr_labels(full, pat.bone.full_label_map, labs, mats, proj)  # (V, L, H, W)
            clean = chans.sum(1)  # (V, H, W)
            sel = [i for i, v in enumerate(labs) if v in pat.bone.labels]
            bone_path = chans[:, sel].sum(1)  # (V, H, W) in-grid bone only
            if self.augment and cfg.p_articulate > 0:
                ar = np.random.default_rng([self.seed, self.rank, q, 1 << 20])  # its own stream: other configs keep theirs
                if ar.random() < cfg.p_articulate:
                    clean = self._posture(pi).repose(clean, mats, proj, ar.uniform(*cfg.articulate_deg))
        t2 = time.perf_counter()
        t_labels = t_aug = 0.0
        volume = torch.from_numpy(np.array(pat.bone.grid, dtype=np.float32))[None]  # (1, G, G, G)
        K = torch.from_numpy(proj.K)
        out = []
        for v in range(cfg.views_per_volume):
            vr = np.random.default_rng([self.seed, self.rank, q, 1 + v])
            pick = vr.choice(pat.pool.shape[0], size=cfg.n_points, replace=False)
            points = np.ascontiguousarray(pat.pool[np.sort(pick)], dtype=np.float32)  # (N, 3)
            ta = time.perf_counter()
            uv, _, pixel = project_points(points, mats[v], proj)
            indptr, indices = positive_sets(points, mats[v], proj)
            tb = time.perf_counter()
            # bone-only views are augmentation (training only; validation stays whole-knee);
            # drawn only where they can be, so other configs keep their random streams
            shown = bone_path[v] if self.augment and cfg.p_bone_only > 0 and vr.random() < cfg.p_bone_only else clean[v]
            drr = augment_image(shown, vr, cfg.augment) if self.augment else shown
            t_labels += tb - ta
            t_aug += time.perf_counter() - tb
            out.append(
                {
                    "volume": volume,
                    "points": torch.from_numpy(points),
                    "drr": torch.from_numpy(np.ascontiguousarray(drr, dtype=np.float32))[None],
                    "mask": torch.from_numpy((bone_path[v] > cfg.mask_threshold).astype(np.float32))[None],
                    "indptr": torch.from_numpy(np.asarray(indptr, dtype=np.int64)),
                    "indices": torch.from_numpy(np.asarray(indices, dtype=np.int64)),
                    "pixel": torch.from_numpy(np.asarray(pixel, dtype=np.int64)),
                    "uv": torch.from_numpy(np.asarray(uv, dtype=np.float32)),
                    "pose": torch.from_numpy(mats[v].copy()),
                    "K": K,
                    "patient": torch.tensor(pi, dtype=torch.int64),
                }
            )
        if tm is not None:
            total = time.perf_counter() - t0
            for k, dt in (("render", t2 - t1), ("labels", t_labels), ("augment", t_aug)):
                tm[k] = tm.get(k, 0.0) + dt
            tm["python"] = tm.get("python", 0.0) + total - (t2 - t1) - t_labels - t_aug
            tm["samples"] = tm.get("samples", 0.0) + cfg.views_per_volume
        return out


def concat_csr(indptrs: Sequence[torch.Tensor], indices: Sequence[torch.Tensor], n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image positive sets (CSR over pixels, columns over that image's ``n`` points)
    stacked into one: row ``b*H*W + p``, column ``b*n + i``."""
    rows, cols, nnz = [], [], 0
    for b, (ptr, idx) in enumerate(zip(indptrs, indices)):
        rows.append(ptr[:-1] + nnz)
        cols.append(idx + b * n)
        nnz += int(ptr[-1])
    rows.append(torch.tensor([nnz], dtype=torch.int64))
    return torch.cat(rows), torch.cat(cols)


def collate(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Batch samples: stack dense fields, concatenate CSRs with offsets, dedupe volumes.

    Returns ``volume`` ``(U, 1, G, G, G)``, ``volume_index`` ``(B,)``, ``points``
    ``(B, N, 3)``, ``drr``/``mask`` ``(B, 1, H, W)``, ``indptr`` ``(B*H*W + 1,)``
    (row ``b*H*W + p``), ``indices`` (column ``b*N + i``), ``pixel`` ``(B, N)``,
    ``uv`` ``(B, N, 2)``, ``pose`` ``(B, 4, 4)``, ``K`` ``(B, 3, 3)``, ``patient`` ``(B,)``.
    """
    if not samples:
        raise ValueError("collate: empty batch")
    n = samples[0]["points"].shape[0]
    hw = samples[0]["drr"].shape[-2] * samples[0]["drr"].shape[-1]
    for s in samples:
        if s["points"].shape[0] != n or s["indptr"].numel() != hw + 1:
            raise ValueError(
                f"collate: samples differ in N ({s['points'].shape[0]} vs {n}) or H*W+1 "
                f"({s['indptr'].numel()} vs {hw + 1})"
            )
    patient = torch.stack([s["patient"] for s in samples])  # (B,)
    first: dict[int, int] = {}
    for b, p in enumerate(patient.tolist()):
        first.setdefault(p, b)
    uniq = list(first)
    indptr, indices = concat_csr([s["indptr"] for s in samples], [s["indices"] for s in samples], n)
    return {
        "volume": torch.stack([samples[first[p]]["volume"] for p in uniq]),  # (U, 1, G, G, G)
        "volume_index": torch.tensor([uniq.index(p) for p in patient.tolist()], dtype=torch.int64),  # (B,)
        "points": torch.stack([s["points"] for s in samples]),  # (B, N, 3)
        "drr": torch.stack([s["drr"] for s in samples]),  # (B, 1, H, W)
        "mask": torch.stack([s["mask"] for s in samples]),  # (B, 1, H, W)
        "indptr": indptr,  # (B*H*W + 1,)
        "indices": indices,  # (nnz,)
        "pixel": torch.stack([s["pixel"] for s in samples]),  # (B, N)
        "uv": torch.stack([s["uv"] for s in samples]),  # (B, N, 2)
        "pose": torch.stack([s["pose"] for s in samples]),  # (B, 4, 4)
        "K": torch.stack([s["K"] for s in samples]),  # (B, 3, 3)
        "patient": patient,  # (B,)
    }


def make_loader(dataset: DrrDataset, num_workers: int) -> DataLoader:
    """A ``DataLoader`` over ``dataset`` with :func:`collate` and safe worker starts
    (``forkserver`` on Linux, else ``spawn``; persistent workers)."""
    kw: dict[str, Any] = {}
    if num_workers > 0:
        ctx = "forkserver" if "forkserver" in torch.multiprocessing.get_all_start_methods() else "spawn"
        kw = dict(multiprocessing_context=ctx, persistent_workers=True, prefetch_factor=4)
    return DataLoader(dataset, batch_size=dataset.batch_size, collate_fn=collate, num_workers=num_workers, **kw)


def prepare_patients(
    cfg: DataConfig, ids: Sequence[str], bone: str, grid_size: int, grid_spacing: float, workers: int = 2, progress: bool = True
) -> list[Path]:
    """Build (or find in ``cfg.cache_dir``) the prepared patients ``ids``; returns their cache dirs."""
    return ensure_cached(specs_for(cfg, ids, bone, grid_size, grid_spacing), cfg.cache_dir, workers, progress)


def batches_for(n_samples: int, batch_size: int) -> int:
    return max(1, math.ceil(n_samples / batch_size))
