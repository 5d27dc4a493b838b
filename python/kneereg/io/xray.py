"""Radiograph input: PNG/TIFF (8/16 bit), NumPy ``.npy`` line integrals, DICOM DX/CR.

Images come back as float32 ``(H, W)`` with *brighter = more attenuation*, the way
radiographs are displayed and DRRs are rendered; the 2-D encoder normalises intensity
itself, so bit depth and scale do not matter. DICOM files carry their projector
(DistanceSourceToDetector, ImagerPixelSpacing); other formats take it from the caller.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Union

import numpy as np

from ..geometry import Projector

__all__ = ["Radiograph", "read_radiograph"]

#: A projector, or a function making one from the image shape ``(H, W)``.
ProjectorArg = Union[Projector, Callable[[tuple[int, int]], Projector], None]


@dataclass
class Radiograph:
    image: np.ndarray  # (H, W) float32, brighter = more attenuation
    projector: Projector
    source: str


def _check_image(img: np.ndarray, source: str) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3].mean(axis=2)  # a colour export of a grey image
    if img.ndim != 2 or min(img.shape) == 0:
        raise ValueError(f"{source}: expected a 2-D grey image, got shape {img.shape}")
    img = img.astype(np.float32)
    if not np.isfinite(img).all():
        raise ValueError(f"{source}: image contains NaN or inf")
    return img


def _dicom(path: Path, projector: ProjectorArg) -> Radiograph:
    import pydicom

    try:
        ds = pydicom.dcmread(str(path))
        img = ds.pixel_array.astype(np.float32)
    except Exception as e:
        raise ValueError(f"{path}: not a readable DICOM image ({type(e).__name__}: {e})") from None
    img = img * float(getattr(ds, "RescaleSlope", 1)) + float(getattr(ds, "RescaleIntercept", 0))
    if getattr(ds, "PhotometricInterpretation", "MONOCHROME2") == "MONOCHROME1":
        img = img.max() - img  # MONOCHROME1 stores dark = attenuating
    img = _check_image(img, str(path))
    if callable(projector):
        projector = projector(img.shape)
    if projector is None:
        sdd = getattr(ds, "DistanceSourceToDetector", None)
        spacing = getattr(ds, "ImagerPixelSpacing", None) or getattr(ds, "PixelSpacing", None)
        if sdd is None or spacing is None:
            raise ValueError(f"{path}: DICOM lacks DistanceSourceToDetector/ImagerPixelSpacing; pass --sdd and --pixel-spacing")
        # DICOM spacing is (row spacing, column spacing) = (dv, du)
        projector = Projector(float(sdd), (float(spacing[1]), float(spacing[0])), img.shape)
    return Radiograph(img, projector, str(path))


def read_radiograph(path: str | os.PathLike, projector: ProjectorArg = None) -> Radiograph:
    """Read a radiograph and its projector.

    Args:
        path: ``.png``, ``.tif``/``.tiff``, ``.npy`` or DICOM (``.dcm`` or no suffix).
        projector: the detector; a callable gets the image shape and returns one.
            Default: DICOM tags, or DESIGN.md's defaults at the image's shape. Its
            shape must match the image.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    name = p.name.lower()
    if name.endswith(".dcm") or "." not in name:
        rad = _dicom(p, projector)
    else:
        if name.endswith(".npy"):
            try:
                img = np.load(p, allow_pickle=False)
            except Exception as e:
                raise ValueError(f"{p}: not a readable .npy array ({type(e).__name__}: {e})") from None
        elif name.endswith((".png", ".tif", ".tiff")):
            import cv2

            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise ValueError(f"{p}: OpenCV could not decode the image")
        else:
            raise ValueError(f"{p}: expected .png, .tif, .npy or DICOM")
        img = _check_image(np.asarray(img), str(p))
        if callable(projector):
            projector = projector(img.shape)
        if projector is None:
            projector = Projector(shape=img.shape)
        rad = Radiograph(img, projector, str(p))
    if rad.image.shape != rad.projector.shape:
        raise ValueError(f"{p}: image shape {rad.image.shape} differs from the projector's {rad.projector.shape}")
    return rad
