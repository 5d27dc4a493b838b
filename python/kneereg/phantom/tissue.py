"""Hounsfield-unit assignment: bone (cortex, trabecular, marrow) and soft tissue.

HU ranges (adult CT, used as the clip limits here):
cortical bone 1200..1900, trabecular 150..450 (mean; texture spreads single voxels),
fatty marrow -50..60, muscle 40..60, fat -120..-80, skin 0..50, tendon ~90,
air -1000. Values at a tissue boundary are mixed by the share of the voxel each
tissue covers (computed from the signed distance), as a scanner's partial volume.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from . import shapes as S
from .params import KneeParams

Array = np.ndarray

AIR_HU = -1000.0
TENDON_HU = 90.0
CORTICAL_RANGE = (1200.0, 1900.0)
TRABECULAR_RANGE = (150.0, 450.0)
CT_NOISE_HU = 12.0  # scanner noise (std) in tissue


def band_noise(rng: np.random.Generator, shape: tuple[int, ...], spacing: tuple[float, float, float], lo_mm: float, hi_mm: float) -> Array:
    """Band-passed Gaussian noise (difference of Gaussians), unit std, float32.

    Keeps structures between ``lo_mm`` and ``hi_mm`` in size: trabecular texture
    for (0.7, 2.5) mm, intermuscular fat septa for larger bands.
    """
    white = rng.standard_normal(shape, dtype=np.float32)
    sig_lo = [lo_mm / h for h in spacing]
    sig_hi = [hi_mm / h for h in spacing]
    out = ndimage.gaussian_filter(white, sig_lo, mode="reflect") - ndimage.gaussian_filter(white, sig_hi, mode="reflect")
    std = float(out.std())
    return out / std if std > 0 else out


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int, int], spacing: tuple[float, float, float], size_mm: float) -> Array:
    """Low-frequency noise of feature size ``size_mm``, unit std, float32.

    Generated on a coarse grid and interpolated up: the full-resolution Gaussian of
    a large sigma over the whole volume would cost seconds.
    """
    step = max(1, int(round(size_mm / 3.0 / min(spacing))))
    coarse_shape = tuple(int(np.ceil(n / step)) + 1 for n in shape)
    coarse = ndimage.gaussian_filter(rng.standard_normal(coarse_shape, dtype=np.float32), size_mm / (step * min(spacing)) / 2.0)
    up = coarse
    for axis, n in enumerate(shape):  # separable linear interpolation, one axis at a time
        pos = np.arange(n, dtype=np.float32) / step
        i0 = np.minimum(pos.astype(np.int64), coarse_shape[axis] - 2)
        w = (pos - i0).reshape([-1 if a == axis else 1 for a in range(3)])
        up = np.take(up, i0, axis=axis) * (1.0 - w) + np.take(up, i0 + 1, axis=axis) * w
    std = float(up.std())
    return up / std if std > 0 else up


def bone_hu(
    sdf: Array, thickness: Array, marrow: Array, texture: Array, p: KneeParams, voxel: float
) -> Array:
    """HU inside one bone given its signed distance and tissue fields (same shape).

    ``thickness``: cortex thickness (mm); ``marrow``: fatty-marrow share (0..1);
    ``texture``: band-passed unit noise; ``voxel``: voxel size for partial volume.
    """
    depth = -sdf
    cortex = np.clip((thickness - depth) / voxel + 0.5, 0.0, 1.0)  # share of cortex in the voxel
    cort = float(np.clip(p.cortical_hu * p.bone_density, *CORTICAL_RANGE))
    trab_mean = float(np.clip(p.trabecular_hu * p.bone_density, *TRABECULAR_RANGE))
    # Denser subchondral/endosteal trabeculae just inside the cortex.
    near = np.exp(-np.maximum(depth - thickness, 0.0) / 2.5)
    trab = trab_mean * (1.0 + 0.35 * texture) + 120.0 * p.bone_density * near
    marrow_hu = p.marrow_hu + 12.0 * texture
    interior = marrow * marrow_hu + (1.0 - marrow) * trab
    return (cortex * cort + (1.0 - cortex) * interior).astype(np.float32)


def soft_tissue_hu(depth: Array, septa: Array, extra_fat: Array, p: KneeParams, voxel: float) -> Array:
    """HU of the limb's soft tissue from the depth below the skin (mm, > 0 inside).

    Layers: skin (~2 mm), subcutaneous fat (``fat_thickness``), muscle with
    intermuscular fat where ``septa`` noise is high or ``extra_fat`` (0..1, the
    popliteal and infrapatellar fat pads) says so; air outside.
    """
    skin_t = 2.0
    fat_t = p.fat_thickness
    body = np.clip(depth / voxel + 0.5, 0.0, 1.0)
    in_fat = np.clip((depth - skin_t) / voxel + 0.5, 0.0, 1.0)
    in_muscle = np.clip((depth - skin_t - fat_t) / voxel + 0.5, 0.0, 1.0)
    septum = S.smoothstep(1.0, 1.6, septa)  # ~10% of the muscle is fat septa
    muscle_share = in_muscle * (1.0 - np.maximum(septum, extra_fat))
    fat_share = in_fat - muscle_share
    skin_share = body - in_fat
    hu = skin_share * p.skin_hu + fat_share * p.fat_hu + muscle_share * p.muscle_hu + (1.0 - body) * AIR_HU
    return hu.astype(np.float32)


def paint_tendons(hu: np.ndarray, grid, body: np.ndarray, segments, voxel: float) -> None:
    """Blend tendon HU into ``hu`` in place along capsules ``(a, b, radius_mm)`` (the
    patellar and quadriceps tendons), with partial volume at the surface, only where
    ``body`` (the soft-tissue SDF) is inside the limb."""
    for a_, b_, r in segments:
        box = grid.box(np.minimum(a_, b_) - r - 2.0, np.maximum(a_, b_) + r + 2.0)
        if box is None:
            continue
        bx, by, bz = grid.axes(box)
        share = np.clip(0.5 - S.capsule(bx, by, bz, tuple(a_), tuple(b_), r) / voxel, 0.0, 1.0) * (body[box] < -2.0)
        hu[box] = hu[box] + share * (TENDON_HU - hu[box])
