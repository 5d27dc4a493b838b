"""Prepared training patients: built once, cached on disk, memory-mapped by workers.

A patient's prepared bone (:class:`~kneereg.data.bone.BoneSample`) plus a pool of
density-sampled points is written as a directory of ``.npy`` files. Data-loader
workers open them with ``mmap_mode="r"``, so every worker shares one copy in the
page cache and nothing large is pickled across processes.

Sources: ``"phantom"`` (``kneereg.phantom.make_knee(seed)``; patient id = seed),
``"cohort"`` (a directory of patient folders with ``ct.nii.gz``, ``labels.nii.gz``,
read by ``kneereg.phantom.cohort.load_patient``; patient id = folder name) and
``"synthetic"`` (the tiny analytic knee of :mod:`kneereg.data.synthetic`, for tests).

The cache key covers the source, patient, bone, grid, margin, phantom resolution,
soft tissue, full-CT flag, pool size, :data:`CACHE_VERSION` and the phantom's
``PHANTOM_VERSION`` when it declares one. It does not hash source files (a
phantom edited while runs are going would otherwise rebuild every patient): after
changing how patients are made, bump a version or use a fresh ``cache_dir``.
Training checkpoints record the directories they used, so a resumed run reads
the very same prepared patients.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import multiprocessing as mp
import numpy as np

from ..volume import Volume
from .bone import BoneSample, prepare_bone

CACHE_VERSION = 1


@dataclass(frozen=True)
class PatientSpec:
    """How to build one prepared patient (hashable; the cache key)."""

    source: str  # "phantom" | "cohort"
    patient: str  # phantom seed (as text) or cohort folder name
    bone: str
    grid_size: int
    grid_spacing: float
    margin_mm: float = 4.0
    phantom_spacing: float = 1.0
    soft_tissue: bool = True
    keep_full: bool = False
    pool_size: int = 100_000
    cohort_dir: str | None = None

    def key(self) -> str:
        payload = json.dumps({**asdict(self), "v": CACHE_VERSION, "code": _code_version(self.source)}, sort_keys=True)
        digest = hashlib.sha1(payload.encode()).hexdigest()[:12]
        return f"{self.source}-{self.patient}-{self.bone}-{digest}"


@dataclass
class Patient:
    """A prepared patient as the dataset uses it.

    ``volume`` (native masked bone) and optionally ``full`` / ``full_label_map`` in
    the prepared frame; ``grid`` ``(G, G, G)``; ``pool`` ``(M, 3)`` float32 points.
    """

    patient: str
    bone: BoneSample
    pool: np.ndarray
    render_labels: tuple[int, ...] = ()  # label values present in full_label_map


def _code_version(source: str) -> str:
    """A version tag of the code that builds ``source`` patients, when it declares
    one (``kneereg.phantom.PHANTOM_VERSION``); otherwise "" (the cache is then
    invalidated by ``CACHE_VERSION`` or by choosing a new ``cache_dir``)."""
    if source != "phantom":
        return ""
    try:
        from .. import phantom

        return str(getattr(phantom, "PHANTOM_VERSION", ""))
    except Exception:
        return ""


def pool_seed(spec: PatientSpec) -> int:
    """Seed of a patient's point pool: a function of source, patient, bone and pool
    size only (not of code versions or of ``keep_full``)."""
    key = f"{spec.source}/{spec.patient}/{spec.bone}/{spec.pool_size}"
    return int(hashlib.sha1(key.encode()).hexdigest()[:8], 16)


def _load_ct(spec: PatientSpec) -> tuple[Any, str]:
    """The patient's CT (HU, labels, spacing, origin) and a name for messages."""
    if spec.source == "phantom":
        from .. import phantom

        return phantom.make_knee(int(spec.patient), spacing=spec.phantom_spacing, soft_tissue=spec.soft_tissue), f"phantom seed {spec.patient}"
    if spec.source == "cohort":
        from ..phantom.cohort import load_patient

        if spec.cohort_dir is None:
            raise ValueError("cohort_dir is required for source='cohort'")
        path = Path(spec.cohort_dir) / spec.patient
        return load_patient(path), str(path)
    if spec.source == "synthetic":
        from .synthetic import make_synthetic_knee

        return make_synthetic_knee(int(spec.patient), spacing=spec.phantom_spacing), f"synthetic seed {spec.patient}"
    raise ValueError(f"source must be 'phantom', 'cohort' or 'synthetic', got {spec.source!r}")


def build_patient(spec: PatientSpec, knee: Any = None, source: str | None = None) -> Patient:
    """Make (phantom) or load (cohort) one patient's CT and prepare its bone
    (``knee``/``source``: an already loaded CT, to prepare several bones from one)."""
    if knee is None:
        knee, source = _load_ct(spec)
    bone = prepare_bone(
        knee.hu,
        knee.labels,
        knee.spacing,
        knee.origin,
        spec.bone,
        grid_size=spec.grid_size,
        grid_spacing=spec.grid_spacing,
        margin_mm=spec.margin_mm,
        units="hu",
        keep_full=spec.keep_full,
        source=source or spec.patient,
    )
    from ..labels import sample_points

    pool = sample_points(bone.volume, spec.pool_size, pool_seed(spec))  # (M, 3) float32
    present = tuple(int(v) for v in np.unique(bone.full_label_map)) if bone.full_label_map is not None else ()
    return Patient(spec.patient, bone, np.asarray(pool, dtype=np.float32), present)


def save_patient(p: Patient, directory: Path) -> None:
    """Write ``p`` as ``.npy`` files plus ``meta.json`` into ``directory`` (atomically:
    a temporary sibling directory renamed into place)."""
    tmp = directory.with_name(directory.name + f".tmp{os.getpid()}")
    tmp.mkdir(parents=True, exist_ok=True)
    b = p.bone
    np.save(tmp / "grid.npy", b.grid)
    np.save(tmp / "volume.npy", b.volume.data)
    np.save(tmp / "label_map.npy", b.label_map)
    np.save(tmp / "pool.npy", p.pool)
    if b.full is not None:
        np.save(tmp / "full.npy", b.full.data)
        np.save(tmp / "full_label_map.npy", b.full_label_map)
    meta: dict[str, Any] = {
        "patient": p.patient,
        "name": b.name,
        "labels": list(b.labels),
        "grid_spacing": b.grid_spacing,
        "spacing": b.volume.spacing.tolist(),
        "origin": b.volume.origin.tolist(),
        "ct_to_bone": b.ct_to_bone.tolist(),
        "full_origin": None if b.full is None else b.full.origin.tolist(),
        "render_labels": list(p.render_labels),
    }
    (tmp / "meta.json").write_text(json.dumps(meta))
    try:
        os.replace(tmp, directory)
    except OSError:  # another process won the race: keep its copy
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def load_patient_cache(directory: Path, mmap: bool = True) -> Patient:
    """Open a cached patient; arrays are read-only memory maps when ``mmap``."""
    meta = json.loads((directory / "meta.json").read_text())
    mode = "r" if mmap else None
    grid = np.load(directory / "grid.npy", mmap_mode=mode)
    vol = Volume(np.load(directory / "volume.npy", mmap_mode=mode), meta["spacing"], meta["origin"])
    full = full_lm = None
    if meta["full_origin"] is not None:
        full = Volume(np.load(directory / "full.npy", mmap_mode=mode), meta["spacing"], meta["full_origin"])
        full_lm = np.load(directory / "full_label_map.npy", mmap_mode=mode)
    bone = BoneSample(
        meta["name"],
        tuple(meta["labels"]),
        grid,
        float(meta["grid_spacing"]),
        vol,
        np.load(directory / "label_map.npy", mmap_mode=mode),
        np.asarray(meta["ct_to_bone"]),
        full,
        full_lm,
    )
    return Patient(meta["patient"], bone, np.load(directory / "pool.npy", mmap_mode=mode), tuple(meta["render_labels"]))


def _build_and_cache(args: tuple[list[PatientSpec], str]) -> int:
    """Build the specs of one patient (one CT made/loaded, several bones prepared)."""
    specs, cache_dir = args
    knee = source = None
    for spec in specs:
        target = Path(cache_dir) / spec.key()
        if not (target / "meta.json").exists():
            if knee is None:
                knee, source = _load_ct(spec)
            save_patient(build_patient(spec, knee, source), target)
    return len(specs)


def ensure_cached(specs: Sequence[PatientSpec], cache_dir: str | os.PathLike[str], workers: int = 2, progress: bool = True) -> list[Path]:
    """Build every missing patient (in ``workers`` fresh processes; specs sharing a
    CT are built from one phantom/CT load) and return the cache directories in
    ``specs`` order."""
    cache = Path(cache_dir).expanduser()
    cache.mkdir(parents=True, exist_ok=True)
    todo: dict[tuple[Any, ...], list[PatientSpec]] = {}
    for s in specs:
        if not (cache / s.key() / "meta.json").exists():
            ct_key = (s.source, s.patient, s.phantom_spacing, s.soft_tissue, s.cohort_dir)
            todo.setdefault(ct_key, []).append(s)
    if todo:
        jobs = [(group, str(cache)) for group in todo.values()]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(jobs), desc="preparing patients", unit="patient")
        if workers > 1 and len(jobs) > 1:
            # spawned processes: the Rust core's thread pool does not survive fork()
            with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=mp.get_context("spawn")) as ex:
                for _ in ex.map(_build_and_cache, jobs):
                    if bar:
                        bar.update()
        else:
            for job in jobs:
                _build_and_cache(job)
                if bar:
                    bar.update()
        if bar:
            bar.close()
    return [cache / s.key() for s in specs]


def cohort_patients(cohort_dir: str | os.PathLike[str]) -> list[str]:
    """Sorted patient folder names of a cohort directory (those holding ``ct.nii.gz``)."""
    root = Path(cohort_dir).expanduser()
    if not root.is_dir():
        raise ValueError(f"cohort_dir: {root} is not a directory")
    names = sorted(p.name for p in root.iterdir() if (p / "ct.nii.gz").exists())
    if not names:
        raise ValueError(f"cohort_dir: no patient folder with ct.nii.gz under {root}")
    return names
