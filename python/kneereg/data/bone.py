"""Prepare one bone of a CT for the model: mask, re-centre, resample.

**The prepared bone frame.** The input CT's frame is the one its arrays are placed
in (voxel ``(i, j, k)`` centre at ``origin + (i, j, k) * spacing`` mm, DESIGN.md
"Bone frame"). The frame of a prepared bone is that CT frame *translated* so that
the bone's centroid (the mean position of its label's voxel centres, unweighted)
is at 0; axes are unchanged. :attr:`BoneSample.ct_to_bone` is the ``(4, 4)`` map
from the CT frame to the prepared frame (``X_bone = X_ct - centroid``), so a pose
``T`` estimated for the prepared bone is ``T @ ct_to_bone`` in the CT frame.

**The model grid.** A ``(G, G, G)`` isotropic grid of spacing ``grid_spacing``
centred on the prepared frame's origin: voxel ``(i, j, k)`` centre at
``grid_origin + (i, j, k) * grid_spacing`` with ``grid_origin = -(G - 1) / 2 *
grid_spacing`` (the same convention as :class:`kneereg.models.ModelConfig`). The
masked attenuation is resampled onto it trilinearly (separably, 0 outside), after a
Gaussian anti-alias filter when the grid is coarser than the CT.

Bone voxels outside the grid box are dropped from the prepared bone (with
``crop_to_grid=True``, the default), so that the native-resolution copy that DRRs
and points come from shows exactly the part of the bone the 3-D encoder sees.

Example::

    >>> knee = kneereg.phantom.make_knee(0)                       # doctest: +SKIP
    >>> femur = prepare_bone(knee.hu, knee.labels, knee.spacing, knee.origin, "femur")
    >>> femur.grid.shape, femur.volume                          # doctest: +SKIP
    ((64, 64, 64), Volume(shape=(...), spacing=(1.0, 1.0, 1.0), origin=(...)))
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from ..io.ct import MU_WATER, hu_to_mu
from ..volume import Volume

#: DESIGN.md label values.
BONES: dict[str, int] = {"femur": 1, "tibia": 2, "fibula": 3, "patella": 4}
#: The whole-knee target: every bone label at once.
KNEE = "knee"

MIN_BONE_VOXELS = 27


@dataclass
class BoneSample:
    """One prepared bone (see the module docstring for the frames).

    Attributes:
        name: ``"femur"``, ..., ``"knee"`` or ``"label<v>"`` for a bare label value.
        labels: the label values that make up the bone.
        grid: ``(G, G, G)`` float32 attenuation (1/mm) on the model grid.
        grid_spacing: mm per grid voxel.
        volume: native-resolution masked attenuation (zero outside the bone), placed
            in the prepared frame; what DRRs and points come from.
        label_map: ``volume``'s shape, uint8: the label of each bone voxel, 0 elsewhere.
        ct_to_bone: ``(4, 4)`` CT frame -> prepared frame (a translation).
        full: optional whole-CT attenuation (all tissue, every bone) in the prepared
            frame, for "full-CT" rendering; ``None`` unless ``keep_full=True``.
        full_label_map: the label map on ``full``'s grid (uint8), bone voxels
            outside the grid box set to 0 when ``crop_to_grid``.
    """

    name: str
    labels: tuple[int, ...]
    grid: np.ndarray
    grid_spacing: float
    volume: Volume
    label_map: np.ndarray
    ct_to_bone: np.ndarray
    full: Volume | None = None
    full_label_map: np.ndarray | None = None

    @property
    def grid_size(self) -> int:
        return int(self.grid.shape[0])

    @property
    def grid_origin(self) -> float:
        """Prepared-frame coordinate (mm, every axis) of grid voxel 0's centre."""
        return -0.5 * (self.grid_size - 1) * self.grid_spacing

    @property
    def centroid_ct(self) -> np.ndarray:
        """The bone centroid in the CT frame (mm)."""
        return -self.ct_to_bone[:3, 3]

    def bone_to_ct(self) -> np.ndarray:
        """``(4, 4)`` prepared frame -> CT frame."""
        m = np.eye(4)
        m[:3, 3] = self.centroid_ct
        return m

    def nbytes(self) -> int:
        n = self.grid.nbytes + self.volume.data.nbytes + self.label_map.nbytes
        if self.full is not None:
            n += self.full.data.nbytes + (self.full_label_map.nbytes if self.full_label_map is not None else 0)
        return n


def resolve_labels(bone: str | int | Sequence[int], label_values: Mapping[str, int] | None = None) -> tuple[str, tuple[int, ...]]:
    """``(name, label values)`` of a bone given by name, value or list of values.

    ``label_values`` maps names to a user's own label values (default :data:`BONES`);
    ``"knee"`` means every bone of that mapping.
    """
    table = dict(BONES if label_values is None else label_values)
    if isinstance(bone, str):
        key = bone.lower()
        if key == KNEE:
            return KNEE, tuple(sorted(set(int(v) for v in table.values())))
        if key not in table:
            raise ValueError(f"bone: unknown name {bone!r}; expected one of {sorted(table) + [KNEE]} or a label value")
        return key, (int(table[key]),)
    if isinstance(bone, (int, np.integer)) and not isinstance(bone, bool):
        names = [k for k, v in table.items() if int(v) == int(bone)]
        return (names[0] if names else f"label{int(bone)}"), (int(bone),)
    values = tuple(int(v) for v in bone)  # type: ignore[union-attr]
    if not values:
        raise ValueError("bone: an empty list of label values")
    return "labels" + "-".join(map(str, values)), values


def _spacing_origin(shape: tuple[int, ...], spacing: Sequence[float] | float, origin: Sequence[float] | np.ndarray | None, source: str = "CT") -> tuple[np.ndarray, np.ndarray]:
    """``(3,)`` spacing (checked > 0) and origin (default: the grid centred on 0) in mm."""
    sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
    if not (np.isfinite(sp).all() and (sp > 0).all()):
        raise ValueError(f"{source}: spacing must be three values > 0 mm, got {spacing!r}")
    org = -(np.asarray(shape) - 1) / 2 * sp if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    return sp, org


def _as_mu(data: np.ndarray, units: str) -> np.ndarray:
    if units == "auto":
        lo, hi = float(np.min(data)), float(np.max(data))
        units = "hu" if (lo < -100.0 or hi > 5.0) else "mu"  # mu of bone is < 0.1 /mm
    if units == "hu":
        return hu_to_mu(data)
    if units == "mu":
        return np.clip(np.asarray(data, dtype=np.float32), 0.0, None)
    raise ValueError(f"units must be 'auto', 'hu' or 'mu', got {units!r}")


def prepare_bone(
    hu_or_mu: np.ndarray,
    labels: np.ndarray,
    spacing: float | Sequence[float],
    origin: Sequence[float] | np.ndarray | None,
    bone: str | int | Sequence[int],
    grid_size: int = 64,
    grid_spacing: float = 2.0,
    margin_mm: float = 4.0,
    units: str = "auto",
    label_values: Mapping[str, int] | None = None,
    crop_to_grid: bool = True,
    keep_full: bool = False,
    antialias: bool = True,
    source: str = "<array>",
) -> BoneSample:
    """Crop, mask, re-centre and resample one bone.

    Args:
        hu_or_mu: ``(I, J, K)`` CT in HU or attenuation (1/mm), see ``units``.
        labels: ``(I, J, K)`` integer label map on the same grid.
        spacing: voxel size (mm), one number or three.
        origin: CT-frame position of voxel (0, 0, 0)'s centre (``None``: centred on 0).
        bone: a name (``"femur"``, ``"tibia"``, ``"fibula"``, ``"patella"``, ``"knee"``),
            a label value or a list of label values.
        grid_size, grid_spacing: the model grid ``G`` and its spacing (mm).
        margin_mm: empty margin kept around the bone's bounding box in ``volume``.
        units: ``"hu"``, ``"mu"`` or ``"auto"`` (HU if any value is < -100 or > 5).
        label_values: name -> label value for a user's segmentation.
        crop_to_grid: drop bone voxels outside the grid box (else: error if any).
        keep_full: also keep the whole CT in the prepared frame (full-CT rendering).
        antialias: Gaussian pre-filter (sigma = (grid_spacing / spacing - 1) / 2
            voxels per axis, 0 where the grid is not coarser) before resampling.
        source: a name for error messages (the file the CT came from).

    Raises:
        ValueError: shape mismatch, NaN/inf, an empty label, a bone of fewer than
            27 voxels, a CT with fewer than 2 voxels along an axis, bad sizes.
    """
    data = np.asarray(hu_or_mu)
    lab = np.asarray(labels)
    if data.ndim != 3:
        raise ValueError(f"{source}: CT must be a 3-D (I, J, K) array, got shape {data.shape}")
    if lab.shape != data.shape:
        raise ValueError(f"{source}: label map shape {lab.shape} differs from the CT shape {data.shape}")
    if min(data.shape) < 2:
        raise ValueError(f"{source}: CT of shape {data.shape} is too small (need >= 2 voxels per axis)")
    if not (np.issubdtype(lab.dtype, np.integer) or lab.dtype == bool):
        raise ValueError(f"{source}: label map must hold integers, got dtype {lab.dtype}")
    if not np.isfinite(data).all():
        raise ValueError(f"{source}: CT contains NaN or inf values")
    if int(grid_size) != grid_size or grid_size < 2:
        raise ValueError(f"grid_size must be an integer >= 2, got {grid_size!r}")
    if not (np.isfinite(grid_spacing) and grid_spacing > 0):
        raise ValueError(f"grid_spacing must be > 0 mm, got {grid_spacing!r}")
    if not margin_mm >= 0:
        raise ValueError(f"margin_mm must be >= 0, got {margin_mm!r}")
    sp, org = _spacing_origin(data.shape, spacing, origin, source)
    name, values = resolve_labels(bone, label_values)

    mask = np.isin(lab, values)  # (I, J, K) bool
    count = int(mask.sum())
    if count == 0:
        present = np.unique(lab).tolist()
        raise ValueError(f"{source}: no voxel has label {list(values)} ({name}); labels present: {present[:20]}")
    if count < MIN_BONE_VOXELS:
        raise ValueError(f"{source}: bone {name} has only {count} voxels (need >= {MIN_BONE_VOXELS})")
    idx = np.argwhere(mask)  # (n, 3)
    centroid = org + idx.mean(0) * sp  # CT mm
    half = 0.5 * (grid_size - 1) * grid_spacing + 0.5 * grid_spacing  # grid box half-size (voxel edges)

    lo_i = np.ceil((centroid - half - org) / sp - 1e-9).astype(int)  # grid box in CT voxel indices
    hi_i = np.floor((centroid + half - org) / sp + 1e-9).astype(int)
    inside = np.all((idx >= lo_i) & (idx <= hi_i), axis=1)  # (n,)
    if not inside.all():
        if not crop_to_grid:
            ext = (idx.max(0) - idx.min(0) + 1) * sp
            raise ValueError(
                f"{source}: bone {name} (extent {np.round(ext, 1).tolist()} mm) exceeds the model grid "
                f"({grid_size} x {grid_spacing} mm = {grid_size * grid_spacing:.1f} mm); "
                "raise grid_spacing or pass crop_to_grid=True"
            )
        keep = np.zeros_like(mask)
        keep[tuple(slice(max(int(a), 0), int(b) + 1) for a, b in zip(lo_i, hi_i))] = True
        mask &= keep
        idx = idx[inside]

    mu = _as_mu(data, units)  # (I, J, K) float32
    pad = np.ceil(margin_mm / sp).astype(int)
    lo = np.maximum(idx.min(0) - pad, 0)
    hi = np.minimum(idx.max(0) + pad + 1, data.shape)
    sl = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    crop_mask = mask[sl]
    crop = np.where(crop_mask, mu[sl], np.float32(0)).astype(np.float32)  # (i, j, k) masked bone
    crop_labels = np.where(crop_mask, lab[sl], 0).astype(np.uint8)
    crop_origin = org + lo * sp - centroid  # prepared frame
    volume = Volume(np.ascontiguousarray(crop), sp, crop_origin)

    grid = resample_to_grid(volume, grid_size, grid_spacing, antialias=antialias)  # (G, G, G)
    ct_to_bone = np.eye(4)
    ct_to_bone[:3, 3] = -centroid
    full = full_labels = None
    if keep_full:
        full = Volume(mu, sp, org - centroid)
        full_labels = np.where(mask | ~np.isin(lab, values), lab, 0).astype(np.uint8)
    return BoneSample(name, values, grid, float(grid_spacing), volume, crop_labels, ct_to_bone, full, full_labels)


def tissue_context(
    hu_or_mu: np.ndarray,
    labels: np.ndarray,
    spacing: Sequence[float] | float,
    origin: Sequence[float] | np.ndarray | None,
    sample: BoneSample,
    margin_mm: float = 50.0,
    units: str = "hu",
    voxel_mm: float | None = 1.5,
    keep_other_bones: bool = False,
    rigid_with: Sequence[int] = (),
) -> Volume:
    """The soft tissue around a prepared bone: what a radiograph shows besides it.

    The CT's attenuation in ``sample.volume``'s box grown by ``margin_mm`` (clipped to
    the CT), every labelled voxel (any bone, this one included) set to water, in the
    prepared frame and on ``sample.volume``'s voxel lattice -- so that
    ``context + bone_contrast(sample.volume)`` is the CT with the other bones replaced
    by soft tissue (:func:`kneereg.refine.refine_pose`'s ``context``); the bone's own
    voxels beyond ``sample.volume`` (a shaft longer than the model's box) keep their
    attenuation, since they move with it. The soft tissue
    of the thigh moves with the femur to first order; the other bones do not, so they
    are left out. A CT finer than ``voxel_mm`` is block-averaged towards it (soft
    tissue is smooth, and the context holds most of the rendered voxels: at 1 mm a
    femur's context is ~5 M voxels); the refinement then renders the two volumes
    separately. ``None`` keeps the CT's voxels. ``keep_other_bones``: the other bones
    keep their attenuation too -- a rigid knee, in which they move with this bone.
    ``rigid_with``: label values of bones that keep their attenuation because they move
    with this one (:func:`group_mates`: the fibula with the tibia).
    """
    mu, lab, sp, org_b = _context_arrays(hu_or_mu, labels, spacing, origin, sample, margin_mm, units)
    # the bone's own voxels beyond its prepared crop (the shaft past the model's box) are
    # the same rigid bone: they keep their attenuation, or the crop's cut would show as an edge
    beyond = np.isin(lab, sample.labels)
    o = np.round((sample.volume.origin - org_b) / sp).astype(int)  # >= 0: the context box holds the crop
    crop = tuple(slice(int(a), int(a + n)) for a, n in zip(o, sample.volume.shape))
    beyond[crop] &= sample.volume.data == 0
    water = (lab > 0) & ~beyond
    if keep_other_bones:
        water &= np.isin(lab, sample.labels)
    if len(rigid_with):
        water &= ~np.isin(lab, np.asarray(rigid_with, dtype=lab.dtype))
    mu = np.where(water, np.float32(MU_WATER), mu).astype(np.float32)
    out = Volume(np.ascontiguousarray(mu), sp, org_b)
    if voxel_mm is not None:
        if not (np.isfinite(voxel_mm) and voxel_mm > 0):
            raise ValueError(f"voxel_mm: expected a voxel size > 0 (mm) or None, got {voxel_mm!r}")
        out = out.block_mean(max(1, int(np.floor(voxel_mm / float(sp.max()) + 1e-9))))
    return out


def _context_arrays(hu_or_mu: np.ndarray, labels: np.ndarray, spacing: Sequence[float] | float, origin: Sequence[float] | np.ndarray | None,
                    sample: BoneSample, margin_mm: float, units: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Attenuation and labels on the box of :func:`_context_box` (checked), its voxel
    size and its origin in the prepared frame."""
    data = np.asarray(hu_or_mu)
    lab = np.asarray(labels)
    if data.shape != lab.shape or data.ndim != 3:
        raise ValueError(f"hu_or_mu, labels: expected two 3-D arrays of one shape, got {data.shape} and {lab.shape}")
    if not (np.isfinite(margin_mm) and margin_mm >= 0):
        raise ValueError(f"margin_mm: expected a margin >= 0 (mm), got {margin_mm!r}")
    sp, org = _spacing_origin(data.shape, spacing, origin)
    sl, org_b = _context_box(data.shape, sp, org, sample, margin_mm)
    mu = _as_mu(data[sl], units)
    return mu, lab[sl], sp, org_b


def _context_box(shape: tuple[int, ...], sp: np.ndarray, org: np.ndarray, sample: BoneSample, margin_mm: float) -> tuple[tuple[slice, ...], np.ndarray]:
    """The CT voxels of ``sample.volume``'s box grown by ``margin_mm`` (clipped to the
    CT), and that sub-grid's origin in the prepared frame."""
    centroid = -sample.ct_to_bone[:3, 3]
    lo_b = np.round((sample.volume.origin + centroid - org) / sp).astype(int)  # the bone crop in CT voxel indices
    pad = np.ceil(margin_mm / sp).astype(int)
    lo = np.maximum(lo_b - pad, 0)
    hi = np.minimum(lo_b + np.asarray(sample.volume.shape) + pad, shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi)), org + lo * sp - centroid


OTHER_BONE_GROUPS: tuple[tuple[str, ...], ...] = (("tibia", "fibula"), ("patella",), ("femur",))
"""The rigid groups :func:`other_bones` splits a knee into (the fibula moves with the tibia)."""


def group_mates(labels: Sequence[int], label_values: Mapping[str, int] | None = None,
                groups: Sequence[Sequence[str]] = OTHER_BONE_GROUPS) -> tuple[int, ...]:
    """Label values of the bones in a rigid group with a bone of ``labels`` (its group
    of ``groups`` less itself): the fibula for the tibia, the tibia for the fibula."""
    table = dict(BONES if label_values is None else label_values)
    mine = {int(v) for v in labels}
    out: set[int] = set()
    for group in groups:
        values = _group_values(group, table)
        if mine & values:
            out |= values - mine
    return tuple(sorted(out))


def _group_values(group: Sequence[str], table: Mapping[str, int]) -> set[int]:
    """The label values of ``group``'s bones that ``table`` holds."""
    return {int(table[name]) for name in group if name in table}


def other_bones(
    hu_or_mu: np.ndarray,
    labels: np.ndarray,
    spacing: Sequence[float] | float,
    origin: Sequence[float] | np.ndarray | None,
    sample: BoneSample,
    margin_mm: float = 50.0,
    units: str = "hu",
    groups: Sequence[Sequence[str]] = OTHER_BONE_GROUPS,
    label_values: Mapping[str, int] | None = None,
) -> list[tuple[str, Volume]]:
    """The other bones near a prepared bone, as rigid groups: what
    :func:`tissue_context` replaced by water.

    For each group of ``groups`` that shares no label with ``sample``, the group's
    contrast over water, ``max(mu - MU_WATER, 0)`` on its labelled voxels, in the box of
    :func:`tissue_context` (the bone's box grown by ``margin_mm``), in the prepared frame
    at the CT's posture -- so ``context + bone_contrast(bone) + sum(others)`` is the CT
    (up to marrow below water). Returns ``[(name, Volume)]``, names joined by ``"+"``;
    groups with no voxel in the box are left out.
    """
    from ..refine import bone_contrast

    mu, lab, sp, org_b = _context_arrays(hu_or_mu, labels, spacing, origin, sample, margin_mm, units)
    mine = set(sample.labels)
    table = dict(BONES if label_values is None else label_values)
    out = []
    for group in groups:
        values = sorted(_group_values(group, table))  # a group the user's labels lack is skipped
        if not values or mine & set(values):
            continue
        inside = np.isin(lab, values)
        if not inside.any():
            continue
        masked = Volume(np.ascontiguousarray(np.where(inside, mu, 0).astype(np.float32)), sp, org_b)
        out.append(("+".join(group), bone_contrast(masked, MU_WATER)))
    return out


def resample_to_grid(volume: Volume, grid_size: int, grid_spacing: float, antialias: bool = True) -> np.ndarray:
    """Trilinear resampling of ``volume`` onto the centred ``(G, G, G)`` model grid.

    Grid voxel ``(a, b, c)`` centre: ``-(G - 1) / 2 * grid_spacing + (a, b, c) *
    grid_spacing`` in ``volume``'s frame; values outside ``volume`` are 0.
    """
    data = volume.data
    if antialias:
        sigma = 0.5 * np.maximum(grid_spacing / volume.spacing - 1.0, 0.0)  # voxels, per axis
        if np.any(sigma > 0):
            data = ndimage.gaussian_filter(data, sigma=sigma, mode="constant", cval=0.0, truncate=2.5)
    axis = -0.5 * (grid_size - 1) * grid_spacing + np.arange(grid_size) * grid_spacing  # (G,) mm
    coords = [(axis - volume.origin[a]) / volume.spacing[a] for a in range(3)]  # fractional indices
    grid = _trilinear_separable(data, coords)
    return np.ascontiguousarray(grid, dtype=np.float32)


def _trilinear_separable(data: np.ndarray, coords: list[np.ndarray]) -> np.ndarray:
    """Sample ``data`` on the tensor-product grid ``coords[0] x coords[1] x coords[2]``
    of fractional indices (linear interpolation per axis, 0 outside)."""
    out = np.asarray(data, dtype=np.float32)
    for axis, c in enumerate(coords):
        n = out.shape[axis]
        i0 = np.floor(c).astype(int)
        w1 = (c - i0).astype(np.float32)
        w0 = 1.0 - w1
        valid0 = (i0 >= 0) & (i0 < n)
        valid1 = (i0 + 1 >= 0) & (i0 + 1 < n)
        a = np.take(out, np.clip(i0, 0, n - 1), axis=axis)
        b = np.take(out, np.clip(i0 + 1, 0, n - 1), axis=axis)
        shape = [1, 1, 1]
        shape[axis] = c.size
        out = a * (w0 * valid0).reshape(shape) + b * (w1 * valid1).reshape(shape)
    return out


def prepare_bone_from_ct(ct: "object", bone: str | int | Sequence[int], label_values: Mapping[str, int] | None = None, **kwargs: object) -> BoneSample:
    """:func:`prepare_bone` for a :class:`kneereg.io.ct.CT` loaded with labels.

    The CT frame is the CT's bone frame (``ct.origin + ijk * ct.spacing``);
    ``ct.bone_to_world`` maps it on to the file's world frame.
    """
    labels = getattr(ct, "labels", None)
    source = str(getattr(ct, "source", "<ct>"))
    if labels is None:
        raise ValueError(f"{source}: the CT has no label map; load it with labels")
    return prepare_bone(ct.hu, labels, ct.spacing, ct.origin, bone, units="hu", label_values=label_values, source=source, **kwargs)  # type: ignore[attr-defined, arg-type]


def prepare_bone_from_files(
    ct_path: str | os.PathLike[str],
    labels_path: str | os.PathLike[str],
    bone: str | int | Sequence[int],
    label_values: Mapping[str, int] | None = None,
    atol_mm: float = 1e-3,
    **kwargs: object,
) -> BoneSample:
    """Load a NIfTI CT (HU) and its segmentation and prepare one bone.

    The two files must share shape and affine (within ``atol_mm``); any label
    values may be used via ``label_values`` (e.g. TotalSegmentator's).
    """
    from ..io.ct import load_nifti

    hu, aff = load_nifti(ct_path)
    lab, laff = load_nifti(labels_path)
    if lab.shape != hu.shape:
        raise ValueError(f"{labels_path}: label map shape {lab.shape} differs from the CT {ct_path} shape {hu.shape}")
    if not np.allclose(aff, laff, atol=atol_mm):
        raise ValueError(
            f"{labels_path}: affine differs from the CT {ct_path}'s (max deviation "
            f"{np.abs(aff - laff).max():.4g}):\n{np.round(laff, 4)}\nvs\n{np.round(aff, 4)}"
        )
    lab = np.rint(lab).astype(np.int64) if not np.issubdtype(lab.dtype, np.integer) else lab
    spacing = np.linalg.norm(aff[:3, :3], axis=0)  # CT frame: world origin + ijk * spacing (as io.ct)
    return prepare_bone(hu, lab, spacing, aff[:3, 3], bone, units="hu", label_values=label_values, source=str(ct_path), **kwargs)  # type: ignore[arg-type]
