"""Write a procedural cohort to disk, and read a patient back.

Layout (the same files a user with real data would have)::

    out_dir/cohort.json              seed, spacing, split, per-patient parameters
    out_dir/patient_000/ct.nii.gz    int16 HU
    out_dir/patient_000/labels.nii.gz  uint8 (1 femur, 2 tibia, 3 fibula, 4 patella)
    out_dir/patient_000/landmarks.json  {name: [x, y, z]} mm, NIfTI world frame

NIfTI affine = diag(spacing) with translation = origin, so the world frame *is*
the bone frame of :mod:`kneereg.phantom.knee`. Patient i uses seed
``seed * 1_000_003 + i`` (a documented function of the cohort seed, so a patient
can be rebuilt alone). The last ``held_out`` share of patients is the held-out
split (by patient, stored in cohort.json). Every file is written to a temporary
name in its directory and moved into place with ``os.replace``, so an interrupted
run never leaves a half-written file under the final name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np

from ..io.atomic import atomic_path
from .knee import Knee, make_knee
from .params import KneeParams

COHORT_FORMAT = "kneereg-phantom-cohort/1"
SOURCES = ("procedural", "llp26", "llp26-train", "llp26-ssm")
AFFINE_TOL_MM = 1e-3


def patient_seed(cohort_seed: int, index: int) -> int:
    """Seed of patient ``index`` in a cohort seeded ``cohort_seed``."""
    return int(cohort_seed) * 1_000_003 + int(index)


def _atomic_write(path: Path, write: Any) -> None:
    """Call ``write(tmp_path)`` then move the result onto ``path`` atomically."""
    with atomic_path(path, suffix=".tmp" + "".join(path.suffixes)) as tmp:  # keep .nii.gz for nibabel
        write(str(tmp))


def _write_json(path: Path, obj: Any) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2)
            f.write("\n")

    _atomic_write(path, write)


def _write_nifti(path: Path, data: np.ndarray, affine: np.ndarray) -> None:
    img = nib.Nifti1Image(data, affine)
    img.header.set_xyzt_units("mm")
    img.set_qform(affine, code=1)  # scanner
    img.set_sform(affine, code=1)
    _atomic_write(path, lambda tmp: nib.save(img, tmp))


def save_patient(knee: Knee, patient_dir: str | os.PathLike[str]) -> None:
    """Write one knee as ct.nii.gz (int16), labels.nii.gz (uint8), landmarks.json."""
    d = Path(patient_dir)
    d.mkdir(parents=True, exist_ok=True)
    affine = knee.affine
    ct = np.rint(np.clip(knee.hu, -1024, 3071)).astype(np.int16)
    _write_nifti(d / "ct.nii.gz", ct, affine)
    _write_nifti(d / "labels.nii.gz", knee.labels.astype(np.uint8), affine)
    lm = {k: [float(c) for c in v] for k, v in knee.landmarks.items()}
    _write_json(d / "landmarks.json", {"frame": "nifti_world_mm", "landmarks": lm, "params": knee.params.to_dict()})


def write_cohort(
    out_dir: str | os.PathLike[str],
    n_patients: int | None,
    seed: int = 0,
    spacing: float = 1.0,
    soft_tissue: bool = True,
    progress: bool = True,
    held_out: float = 0.2,
    source: str = "procedural",
    variation: Any = None,
) -> dict[str, Any]:
    """Generate ``n_patients`` knees into ``out_dir`` and write ``cohort.json``.

    Args:
        out_dir: created if missing; existing patient folders are overwritten.
        n_patients: > 0 (``source='llp26'``: None means one knee per subject, 26).
        seed: cohort seed (int >= 0); patient i uses ``patient_seed(seed, i)``.
        spacing: voxel size, mm (> 0).
        soft_tissue: muscle/fat/skin around the bones.
        progress: tqdm progress bar.
        held_out: share of patients (the last ones) in the held-out split, 0..1
            (procedural only; LLP26 splits by subject).
        source: 'procedural' (``make_knee``), 'llp26' (``make_llp26_knee``, one knee
            per subject in turn, held-out subjects included and marked so),
            'llp26-train' (the 20 training subjects in turn, left then mirrored
            right, each warped and scaled by ``variation``) or 'llp26-ssm' (new
            shapes from the training-only shape model, warped and scaled, sides
            alternating): :mod:`kneereg.phantom.llp26_ssm`. The last two hold no
            held-out subject and are all 'train'.
        variation: a :class:`~kneereg.phantom.llp26_ssm.ShapeVariation` for the
            'llp26-train' / 'llp26-ssm' sources (None: its defaults).

    Returns:
        The cohort.json content (dict).
    """
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    if source == "llp26" and n_patients is None:
        from .llp26 import N_SUBJECTS

        n_patients = N_SUBJECTS
    if isinstance(n_patients, bool) or not isinstance(n_patients, (int, np.integer)) or n_patients <= 0:
        raise ValueError(f"n_patients must be a positive int, got {n_patients!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    if not isinstance(spacing, (int, float, np.floating, np.integer)) or not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"spacing must be a positive number (mm), got {spacing!r}")
    if not (0.0 <= held_out < 1.0):
        raise ValueError(f"held_out must be in [0, 1), got {held_out!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_held = int(round(held_out * n_patients)) if n_patients > 1 else 0
    names = [f"patient_{i:03d}" for i in range(n_patients)]
    patients = []
    iterator: Any = range(n_patients)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="synth knees", unit="patient")
    if source == "llp26":
        from . import llp26

        subjects = [i % llp26.N_SUBJECTS for i in range(n_patients)]
        held = [names[i] for i in range(n_patients) if subjects[i] in llp26.LLP26_HELD_OUT]
        split = {"train": [nm for nm in names if nm not in held], "held_out": held}
    elif source in ("llp26-train", "llp26-ssm"):
        from . import llp26, llp26_ssm

        var = llp26_ssm.ShapeVariation() if variation is None else variation
        split = {"train": list(names), "held_out": []}
    else:
        split = {"train": names[: n_patients - n_held], "held_out": names[n_patients - n_held :]}
    for i in iterator:
        pseed = patient_seed(seed, i)
        knee: Knee
        if source == "llp26":
            knee = llp26.make_llp26_knee(subjects[i], spacing=float(spacing), soft_tissue=soft_tissue, seed=pseed)
            params = knee.params
        elif source in ("llp26-train", "llp26-ssm"):
            n_train = len(llp26.LLP26_TRAIN)
            kind = "ssm" if source == "llp26-ssm" else f"subject:{llp26.LLP26_TRAIN[i % n_train]}"
            side = ("left", "right")[(i % 2) if source == "llp26-ssm" else (i // n_train) % 2]
            shape, shape_info = llp26_ssm.sample_training_shape(pseed, kind, var)
            knee = llp26.make_llp26_knee(shape, spacing=float(spacing), soft_tissue=soft_tissue, seed=pseed, side=side)
            knee.info["shape_draw"] = shape_info
            params = knee.params
        else:
            params = KneeParams.sample(pseed)
            knee = make_knee(params, spacing=float(spacing), soft_tissue=soft_tissue)
        save_patient(knee, out / names[i])
        entry = {"name": names[i], "seed": pseed, "shape": list(knee.hu.shape), "params": params.to_dict()}
        if source.startswith("llp26"):
            entry.update(subject=int(getattr(knee, "subject", -1)), llp26=getattr(knee, "info", {}))
        patients.append(entry)
    meta = {
        "format": COHORT_FORMAT,
        "source": source,
        "seed": int(seed),
        "n_patients": int(n_patients),
        "spacing_mm": float(spacing),
        "soft_tissue": bool(soft_tissue),
        "labels": {"1": "femur", "2": "tibia", "3": "fibula", "4": "patella"},
        "split": split,
        "patients": patients,
    }
    if source.startswith("llp26"):
        meta["llp26"] = {
            "package": llp26.LLP26_PACKAGE,
            "license": llp26.LLP26_LICENSE,
            "license_file": "LICENSES/LLP26-MPL-2.0.txt",
            "subject_split": {"train": list(llp26.LLP26_TRAIN), "held_out": list(llp26.LLP26_HELD_OUT)},
        }
    _write_json(out / "cohort.json", meta)
    return meta


def _load_nifti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    if not path.is_file():
        raise FileNotFoundError(f"missing file: {path}")
    try:
        img = nib.load(str(path))
        data = np.asarray(img.dataobj)
    except Exception as e:  # nibabel raises many types on corrupt input
        raise ValueError(f"cannot read NIfTI file {path}: {e}") from e
    if data.ndim != 3:
        raise ValueError(f"{path}: expected a 3D volume, got shape {data.shape}")
    return data, np.asarray(img.affine, dtype=np.float64)


def load_patient(patient_dir: str | os.PathLike[str]) -> Knee:
    """Read a patient folder written by ``write_cohort`` back into a ``Knee``.

    Checks that ct and labels have the same shape and affine, and that the affine
    is axis-aligned (diag(spacing) + origin, the bone frame). Raises
    ``FileNotFoundError`` / ``ValueError`` naming the offending file.
    """
    d = Path(patient_dir)
    ct, a_ct = _load_nifti(d / "ct.nii.gz")
    lab, a_lab = _load_nifti(d / "labels.nii.gz")
    if ct.shape != lab.shape:
        raise ValueError(f"{d / 'labels.nii.gz'}: shape {lab.shape} differs from ct.nii.gz shape {ct.shape}")
    if not np.allclose(a_ct, a_lab, atol=AFFINE_TOL_MM):
        raise ValueError(f"{d / 'labels.nii.gz'}: affine differs from ct.nii.gz\n{a_lab}\nvs\n{a_ct}")
    lin = a_ct[:3, :3]
    spacing = np.diag(lin).copy()
    if not np.allclose(lin, np.diag(spacing), atol=1e-6) or np.any(spacing <= 0):
        raise ValueError(f"{d / 'ct.nii.gz'}: affine is not diag(spacing) + origin (bone frame):\n{a_ct}")
    lm_path = d / "landmarks.json"
    if not lm_path.is_file():
        raise FileNotFoundError(f"missing file: {lm_path}")
    try:
        with open(lm_path) as f:
            meta = json.load(f)
        landmarks = {k: np.asarray(v, dtype=np.float64) for k, v in meta["landmarks"].items()}
        params = KneeParams.from_dict(meta["params"]) if "params" in meta else KneeParams()
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"cannot read landmarks file {lm_path}: {e}") from e
    if any(v.shape != (3,) for v in landmarks.values()):
        raise ValueError(f"{lm_path}: every landmark must be 3 numbers")
    if not np.issubdtype(lab.dtype, np.integer) or lab.min() < 0 or lab.max() > 4:
        raise ValueError(f"{d / 'labels.nii.gz'}: labels must be integers 0..4, got {lab.dtype} in [{lab.min()}, {lab.max()}]")
    return Knee(
        hu=ct.astype(np.float32),
        labels=lab.astype(np.uint8),
        spacing=(float(spacing[0]), float(spacing[1]), float(spacing[2])),
        origin=a_ct[:3, 3].copy(),
        landmarks=landmarks,
        params=params,
    )
