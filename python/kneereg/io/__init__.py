"""File input/output: CT volumes (NIfTI, DICOM series), radiographs, atomic writes."""

from .ct import CT, MU_WATER, hu_to_mu, load_ct

__all__ = ["CT", "MU_WATER", "hu_to_mu", "load_ct"]
