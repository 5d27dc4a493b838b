"""Training data: bone preparation, on-the-fly DRR samples, domain randomisation."""

from .augment import AugmentConfig, augment_image
from .bone import BONES, KNEE, BoneSample, prepare_bone, prepare_bone_from_ct, prepare_bone_from_files, resample_to_grid
from .dataset import DataConfig, DrrDataset, collate, make_loader, prepare_patients, split_patients
from .patients import Patient, PatientSpec, build_patient, ensure_cached, load_patient_cache

__all__ = [
    "BONES",
    "KNEE",
    "AugmentConfig",
    "BoneSample",
    "DataConfig",
    "DrrDataset",
    "Patient",
    "PatientSpec",
    "augment_image",
    "build_patient",
    "collate",
    "ensure_cached",
    "load_patient_cache",
    "make_loader",
    "prepare_bone",
    "prepare_bone_from_ct",
    "prepare_bone_from_files",
    "prepare_patients",
    "resample_to_grid",
    "split_patients",
]
