"""2-D image files: DRR/radiograph writing (PNG, 16-bit PNG/TIFF, .npy, NIfTI), atomically."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .atomic import atomic_path

__all__ = ["to_display", "write_image", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".npy", ".nii", ".nii.gz")


def to_display(img: np.ndarray, bits: int = 8) -> np.ndarray:
    """Map line integrals to display values (brighter = more attenuation), min-max scaled."""
    if bits not in (8, 16):
        raise ValueError(f"bits: expected 8 or 16, got {bits!r}")
    a = np.asarray(img, dtype=np.float64)
    lo, hi = float(a.min()), float(a.max())
    scale = (2**bits - 1) / (hi - lo) if hi > lo else 0.0
    out = np.round((a - lo) * scale)
    return out.astype(np.uint8 if bits == 8 else np.uint16)


def write_image(path: str | os.PathLike, img: np.ndarray, pixel_spacing: tuple[float, float] = (1.0, 1.0), bits: int = 8) -> Path:
    """Write a ``(H, W)`` image; the format follows the suffix.

    ``.npy`` and ``.nii[.gz]`` keep the float32 line integrals; ``.png``/``.tif`` store a
    display image of ``bits`` depth. The file appears atomically.
    """
    p = Path(path)
    name = p.name.lower()
    if not name.endswith(IMAGE_SUFFIXES):
        raise ValueError(f"{p}: expected one of {', '.join(IMAGE_SUFFIXES)}")
    a = np.asarray(img)
    if a.ndim != 2:
        raise ValueError(f"img: expected a (H, W) image, got shape {a.shape}")
    with atomic_path(p) as tmp:
        if name.endswith(".npy"):
            np.save(tmp, a.astype(np.float32))
        elif name.endswith((".nii", ".nii.gz")):
            import nibabel as nib

            # NIfTI axes are (i, j) = (u, v): store img[v, u] transposed
            aff = np.diag([pixel_spacing[0], pixel_spacing[1], 1.0, 1.0])
            nib.save(nib.Nifti1Image(np.ascontiguousarray(a.T[:, :, None], dtype=np.float32), aff), str(tmp))
        else:
            import cv2

            if not cv2.imwrite(str(tmp), to_display(a, bits)):
                raise OSError(f"{p}: OpenCV could not write the image")
    return p
