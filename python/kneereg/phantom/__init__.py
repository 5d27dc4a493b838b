"""Procedural knee cohort: CT-like volumes, label maps and landmarks per patient.

``make_knee(seed_or_params)`` builds one patient (femur, tibia, fibula, patella with
cortical shell, trabecular texture, marrow and optional soft tissue);
``write_cohort`` writes a cohort of them as NIfTI + JSON, ``load_patient`` reads
one back. Frames and side conventions: :mod:`kneereg.phantom.knee`.
"""

from .cohort import load_patient, write_cohort
from .knee import FEMORAL_LANDMARKS, LABELS, Knee, make_knee
from .params import RANGES, KneeParams

__all__ = ["FEMORAL_LANDMARKS", "LABELS", "RANGES", "Knee", "KneeParams", "load_patient", "make_knee", "write_cohort"]
