"""CT input: NIfTI and DICOM series -> a canonical (RAS) grid in Hounsfield units.

Loaders reorient the array so its axes run along +x (towards patient Right),
+y (posterior->anterior) and +z (inferior->superior) of the file's world frame (RAS,
as nibabel reports it), which is DESIGN.md's bone-frame axis order. The bone frame of a
loaded CT is the world frame up to the (usually identity) rotation of the file's
direction cosines: :attr:`CT.bone_to_world` maps one to the other, so poses can be
written in world coordinates any other tool understands.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ..volume import Volume

__all__ = ["CT", "MU_WATER", "hu_to_mu", "load_ct", "load_nifti", "load_dicom_series"]

#: Linear attenuation of water (1/mm) at a typical diagnostic effective energy (~70 keV).
MU_WATER = 0.02


def hu_to_mu(hu: np.ndarray, mu_water: float = MU_WATER) -> np.ndarray:
    """Attenuation ``mu = mu_water * (1 + HU / 1000)`` (1/mm), clipped at 0; float32."""
    out = np.multiply(hu, np.float32(mu_water / 1000.0), dtype=np.float32)  # one new array, then in place
    out += np.float32(mu_water)
    return np.maximum(out, np.float32(0.0), out=out)


@dataclass
class CT:
    """A CT in canonical orientation.

    Attributes:
        hu: ``(I, J, K)`` float32 Hounsfield units, axes along world +x, +y, +z (RAS).
        affine: ``(4, 4)`` voxel index -> world mm (RAS), after reorientation.
        labels: optional ``(I, J, K)`` uint8-or-wider segmentation on the same grid.
        source: where it was read from (for error messages).
    """

    hu: np.ndarray
    affine: np.ndarray
    labels: np.ndarray | None = None
    source: str = "<array>"

    def __post_init__(self) -> None:
        if self.hu.ndim != 3 or self.hu.size == 0:
            raise ValueError(f"{self.source}: expected a non-empty 3-D CT, got shape {self.hu.shape}")
        if self.affine.shape != (4, 4) or not np.isfinite(self.affine).all():
            raise ValueError(f"{self.source}: expected a finite (4, 4) affine, got {self.affine}")
        if self.labels is not None and self.labels.shape != self.hu.shape:
            raise ValueError(f"{self.source}: label map shape {self.labels.shape} differs from the CT's {self.hu.shape}")

    @classmethod
    def from_grid(cls, hu: np.ndarray, spacing, origin, labels: np.ndarray | None = None, source: str = "<array>") -> "CT":
        """An axis-aligned CT from its grid: ``spacing`` (mm, per axis) and the world
        position of voxel (0, 0, 0) (e.g. a phantom knee's ``hu, spacing, origin``)."""
        aff = np.diag([*np.broadcast_to(np.asarray(spacing, np.float64), (3,)), 1.0])
        aff[:3, 3] = np.asarray(origin, np.float64)
        return cls(hu=np.ascontiguousarray(hu, np.float32), affine=aff, labels=labels, source=source)

    @property
    def spacing(self) -> np.ndarray:
        """Voxel size (mm) along each array axis."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    @property
    def origin(self) -> np.ndarray:
        """Bone-frame position of voxel (0, 0, 0): its world position."""
        return self.affine[:3, 3].copy()

    @property
    def bone_to_world(self) -> np.ndarray:
        """(4, 4) rigid map from the bone frame (``origin + ijk * spacing``) to world mm.

        The identity for an axis-aligned CT; the direction-cosine rotation otherwise.
        """
        D = self.affine[:3, :3] / self.spacing
        m = np.eye(4)
        m[:3, :3] = D
        m[:3, 3] = self.affine[:3, 3] - D @ self.origin
        return m

    def volume(self, mu: bool = True, label: int | None = None) -> Volume:
        """The CT as a :class:`Volume` (attenuation by default), optionally masked to
        the voxels of one ``label``."""
        data = hu_to_mu(self.hu) if mu else self.hu.astype(np.float32)
        if label is not None:
            mask = self.mask(label)
            data = np.where(mask, data, np.float32(0))
        return Volume(data, self.spacing, self.origin)

    def mask(self, label: int) -> np.ndarray:
        if self.labels is None:
            raise ValueError(f"{self.source}: no label map loaded; pass labels= to load_ct")
        mask = self.labels == label
        if not mask.any():
            present = np.unique(self.labels).tolist()
            raise ValueError(f"{self.source}: no voxel has label {label}; labels present: {present[:20]}")
        return mask

    def crop_to_label(self, label: int, margin_mm: float = 10.0) -> "CT":
        """The sub-volume around ``label``'s bounding box plus ``margin_mm`` per side."""
        idx = np.argwhere(self.mask(label))
        pad = np.ceil(margin_mm / self.spacing).astype(int)
        lo = np.maximum(idx.min(0) - pad, 0)
        hi = np.minimum(idx.max(0) + pad + 1, self.hu.shape)
        sl = tuple(slice(a, b) for a, b in zip(lo, hi))
        aff = self.affine.copy()
        aff[:3, 3] = self.affine[:3, :3] @ lo + self.affine[:3, 3]
        labels = None if self.labels is None else self.labels[sl]
        return replace(self, hu=np.ascontiguousarray(self.hu[sl]), affine=aff, labels=labels)

    def resample(self, spacing: float) -> "CT":
        """Resample to isotropic ``spacing`` mm (trilinear HU, nearest labels), keeping
        the first and last voxel centres of every axis."""
        import torch
        import torch.nn.functional as F

        if not (np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"spacing: expected a value > 0 mm, got {spacing!r}")
        old = self.spacing
        n = np.asarray(self.hu.shape)
        m = np.maximum(np.round((n - 1) * old / spacing).astype(int) + 1, 1)
        size = tuple(int(x) for x in m)
        t = torch.from_numpy(np.ascontiguousarray(self.hu, dtype=np.float32))[None, None]
        hu = F.interpolate(t, size=size, mode="trilinear", align_corners=True)[0, 0].numpy()
        labels = None
        if self.labels is not None:
            # nearest on the same grid: index of the closest original centre
            axes = [np.clip(np.round(np.arange(mi) * (ni - 1) / max(mi - 1, 1)).astype(int), 0, ni - 1) for mi, ni in zip(m, n)]
            labels = self.labels[np.ix_(*axes)]
        new_sp = np.where(m > 1, (n - 1) * old / np.maximum(m - 1, 1), old)
        aff = self.affine.copy()
        aff[:3, :3] = self.affine[:3, :3] / old * new_sp
        return replace(self, hu=hu, affine=aff, labels=labels)


def _canonical(data: np.ndarray, affine: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reorient so array axes follow world +x, +y, +z as closely as possible (a view)."""
    import nibabel as nib

    ornt = nib.orientations.io_orientation(affine)
    target = nib.orientations.axcodes2ornt(("R", "A", "S"))
    tf = nib.orientations.ornt_transform(ornt, target)
    out = nib.orientations.apply_orientation(data, tf)
    aff = affine @ nib.orientations.inv_ornt_aff(tf, data.shape)
    return out, aff  # a view: the caller's one conversion to C order and float32 makes the copy


def load_nifti(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Raw ``(data, affine)`` of a NIfTI file, reoriented to RAS."""
    import nibabel as nib

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file")
    try:
        img = nib.load(str(p))
        data = np.asarray(img.dataobj)
    except Exception as e:  # nibabel raises many types on corrupt files
        raise ValueError(f"{p}: not a readable NIfTI file ({type(e).__name__}: {e})") from None
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{p}: expected a 3-D volume, got shape {data.shape}")
    return _canonical(data, np.asarray(img.affine, dtype=np.float64))


def load_dicom_series(directory: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """HU volume and RAS affine of the one CT series in ``directory``.

    Slices are sorted by their position along the slice normal; rescale slope and
    intercept are applied per slice; inconsistent orientation, size or spacing raises.
    """
    import pydicom

    d = Path(directory)
    files = sorted(f for f in d.iterdir() if f.is_file()) if d.is_dir() else []
    slices = []
    for f in files:
        try:
            ds = pydicom.dcmread(str(f), stop_before_pixels=False)
        except Exception:
            continue  # not DICOM (e.g. a DICOMDIR sidecar or a text file)
        if "PixelData" in ds and "ImagePositionPatient" in ds:
            slices.append(ds)
    if len(slices) < 2:
        raise ValueError(f"{d}: expected a DICOM series of >= 2 image slices, found {len(slices)}")
    series = {s.SeriesInstanceUID for s in slices if "SeriesInstanceUID" in s}
    if len(series) > 1:
        raise ValueError(f"{d}: holds {len(series)} series; put one CT series per directory")
    iop = np.asarray(slices[0].ImageOrientationPatient, dtype=float)
    row, col = iop[:3], iop[3:]
    normal = np.cross(row, col)
    for s in slices:
        if not np.allclose(np.asarray(s.ImageOrientationPatient, float), iop, atol=1e-4):
            raise ValueError(f"{d}: slices have different ImageOrientationPatient")
        if (s.Rows, s.Columns) != (slices[0].Rows, slices[0].Columns):
            raise ValueError(f"{d}: slices have different sizes")
    slices.sort(key=lambda s: float(np.dot(np.asarray(s.ImagePositionPatient, float), normal)))
    pos = np.array([np.asarray(s.ImagePositionPatient, float) for s in slices])
    gaps = np.diff(pos @ normal)
    if np.any(gaps <= 1e-6) or np.ptp(gaps) > 0.01 * max(abs(gaps.mean()), 1e-6) + 1e-3:
        raise ValueError(f"{d}: slice positions are duplicated or unevenly spaced (gaps {np.unique(np.round(gaps, 3))[:5]} mm)")
    dr, dc = (float(x) for x in slices[0].PixelSpacing)  # row spacing, column spacing
    vol = np.stack(
        [s.pixel_array.astype(np.float32) * float(getattr(s, "RescaleSlope", 1)) + float(getattr(s, "RescaleIntercept", 0)) for s in slices],
        axis=-1,
    )  # (rows, cols, slices)
    # array index (r, c, k) -> LPS: pos0 + c*dc*row + r*dr*col + k*gap*normal
    lps = np.eye(4)
    lps[:3, 0] = col * dr
    lps[:3, 1] = row * dc
    lps[:3, 2] = normal * gaps.mean()
    lps[:3, 3] = pos[0]
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ lps
    return _canonical(vol, ras)


def _read(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    p = Path(path)
    if p.is_dir():
        return load_dicom_series(p)
    if p.name.endswith((".nii", ".nii.gz")):
        return load_nifti(p)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such file or directory")
    raise ValueError(f"{p}: expected a .nii/.nii.gz file or a DICOM series directory")


def c_order(a: np.ndarray, dtype: npt.DTypeLike) -> np.ndarray:
    """``a`` as a C-contiguous array of ``dtype`` (no copy if it is one already).

    A NIfTI volume arrives in Fortran order (x fastest) and reoriented as a strided view;
    numpy's one-pass copy to C order then reads one element per cache line. Copied one
    slice of the axis that is neither the source's fastest nor the destination's at a
    time, both sides of each slice stay in cache (timings: README, benchmarks/cli_start.py)."""
    a = np.asarray(a)
    if a.ndim != 3 or a.flags.c_contiguous or a.size == 0:
        return np.ascontiguousarray(a, dtype=dtype)
    fast = int(np.argmin(np.abs(a.strides)))
    if fast == 2:  # rows already run along the last axis: a streaming copy
        return np.ascontiguousarray(a, dtype=dtype)
    m = 1 if fast == 0 else 0
    out = np.empty(a.shape, dtype=dtype)
    for s in range(a.shape[m]):
        idx = (slice(None),) * m + (s,)
        out[idx] = a[idx]
    return out


def load_ct(path: str | os.PathLike, labels: str | os.PathLike | None = None, label_map: dict[int, int] | None = None) -> CT:
    """Load a CT (NIfTI file or DICOM series directory) and optionally its segmentation.

    Args:
        path: the CT; NIfTI values are taken as HU.
        labels: a label-map file on the same grid (same shape and affine).
        label_map: ``{file_value: kneereg_value}`` to map a user's label values onto
            DESIGN.md's (1 femur, 2 tibia, 3 fibula, 4 patella); unmapped values -> 0.
    """
    hu, aff = _read(path)
    integer = hu.dtype.kind in "iub"  # integer voxels (most CTs) are finite: no scan needed
    hu = c_order(hu, np.float32)
    if not integer and not np.isfinite(hu).all():
        raise ValueError(f"{path}: CT contains NaN or inf voxels")
    lab = None
    if labels is not None:
        lab, laff = _read(labels)
        if lab.shape != hu.shape:
            raise ValueError(f"{labels}: label map shape {lab.shape} differs from the CT's {hu.shape} ({path})")
        if not np.allclose(laff, aff, atol=1e-3):
            raise ValueError(f"{labels}: label map affine differs from the CT's ({path}):\n{laff}\nvs\n{aff}")
        lab = c_order(lab, np.int64) if lab.dtype.kind in "iu" else np.rint(c_order(lab, lab.dtype)).astype(np.int64)
        if label_map:
            out = np.zeros(lab.shape, np.uint8)
            for src, dst in label_map.items():
                out[lab == src] = dst
            lab = out
        elif lab.min() < 0 or lab.max() > 255:
            raise ValueError(f"{labels}: label values must be in 0..255 (or pass label_map), got [{lab.min()}, {lab.max()}]")
        lab = lab.astype(np.uint8)
    return CT(hu=hu, affine=aff, labels=lab, source=str(path))
