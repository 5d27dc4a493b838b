"""The :class:`Volume`: a float32 attenuation grid placed in the bone frame."""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Sequence

import numpy as np

__all__ = ["Volume", "SLAB_PLANES", "SHEAR_QUANTUM", "SLAB_STACKS_KEPT"]

SLAB_PLANES = 4
"""The ``"slabs"`` DRR method's default planes per sample along the finest axis."""

SHEAR_QUANTUM = 1.0 / 64
"""Slab shears are rounded to this (index units per plane): nearby views share a stack,
and the rounding's tilt (<= 1/128) is far below a detector cone's spread (~0.1)."""

SLAB_STACKS_KEPT = 4
"""Slab stacks a volume keeps (the most recently used; each ~3/k of the volume's memory,
so at the default 4 planes a sample the four hold ~3x the volume): a two-view
registration's views fit, a sweep of many views rebuilds."""

_SLABS_LOCK = threading.Lock()  # the volumes' stack caches, shared by threads that render


class Volume:
    """A dense ``(I, J, K)`` float32 grid with spacing and origin (DESIGN.md "Bone frame").

    Voxel ``(i, j, k)`` has its centre at ``origin + (i, j, k) * spacing`` (mm) and covers
    +-half a spacing around it. A C-contiguous float32 array is used as is (no copy);
    anything else is converted once.

    Args:
        data: ``(I, J, K)`` attenuation (1/mm), finite.
        spacing: voxel size ``(s0, s1, s2)`` mm, or one number for isotropic voxels.
        origin: bone-frame position of voxel (0, 0, 0)'s centre; default centres the
            volume on 0.

    Example:
        >>> v = Volume(np.ones((4, 4, 4), np.float32), spacing=2.0)
        >>> v.origin
        array([-3., -3., -3.])
    """

    __slots__ = ("data", "spacing", "origin", "_slabs")

    def __init__(self, data: np.ndarray, spacing: float | Sequence[float] = 1.0, origin: Sequence[float] | np.ndarray | None = None):
        arr = np.asarray(data)
        if arr.ndim != 3:
            raise ValueError(f"data: expected a 3-D (I, J, K) array, got shape {arr.shape}")
        if arr.size == 0:
            raise ValueError(f"data: expected a non-empty volume, got shape {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer) or arr.dtype == bool):
            raise ValueError(f"data: expected a real-valued array, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.isfinite(arr).all():
            raise ValueError("data: contains NaN or inf; expected finite attenuation values")
        sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
        if not (np.isfinite(sp).all() and (sp > 0).all()):
            raise ValueError(f"spacing: expected three finite values > 0 mm, got {spacing!r}")
        if origin is None:
            org = -(np.asarray(arr.shape, dtype=np.float64) - 1) / 2 * sp
        else:
            org = np.asarray(origin, dtype=np.float64).reshape(-1)
            if org.shape != (3,) or not np.isfinite(org).all():
                raise ValueError(f"origin: expected three finite values (mm), got {origin!r}")
        self.data = arr
        self.spacing = sp
        self.origin = org
        self._slabs: OrderedDict[tuple, np.ndarray] = OrderedDict()

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.data.shape  # type: ignore[return-value]

    @property
    def extent(self) -> np.ndarray:
        """Physical size of the volume box (mm) per axis."""
        return np.asarray(self.shape) * self.spacing

    @property
    def centre(self) -> np.ndarray:
        """Bone-frame position (mm) of the volume box's centre."""
        return self.origin + (np.asarray(self.shape) - 1) / 2 * self.spacing

    def voxel_to_bone(self) -> np.ndarray:
        """(4, 4) matrix from voxel indices ``(i, j, k, 1)`` to bone-frame mm."""
        m = np.diag([*self.spacing, 1.0])
        m[:3, 3] = self.origin
        return m

    def core_args(self) -> tuple[np.ndarray, tuple[float, float, float], tuple[float, float, float]]:
        return self.data, tuple(self.spacing), tuple(self.origin)  # type: ignore[return-value]

    def slab_step(self, step: float | None = None) -> float:
        """The ``"slabs"`` method's sample spacing (mm): ``step``, checked, or by default
        :data:`SLAB_PLANES` of the finest voxel spacing."""
        step = SLAB_PLANES * float(self.spacing.min()) if step is None else step
        if isinstance(step, bool) or not (isinstance(step, (int, float, np.floating, np.integer)) and np.isfinite(step) and step > 0):
            raise ValueError(f"step: expected a finite step > 0 mm, got {step!r}")
        return float(step)

    def slab_shear(self, rays: Sequence[Sequence[float]] | np.ndarray | None) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        """Per axis ``a``, the slopes (index units of the two other axes, in order, per
        plane along ``a``) of the line the slab stack's copy ``a`` is averaged along for a
        view whose rays run along the bone-frame directions ``rays`` (``(N, 3)`` mm, e.g.
        :func:`kneereg.drr.view_directions`): the mean slopes of the rays dominant along
        ``a`` (those that sample copy ``a``); zero where no ray is, and for ``None``;
        rounded to :data:`SHEAR_QUANTUM`."""
        if rays is None:
            return ((0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
        d = np.asarray(rays, dtype=np.float64)
        d = d.reshape(1, -1) if d.ndim == 1 else d
        if d.ndim != 2 or d.shape[1] != 3 or len(d) == 0 or not np.isfinite(d).all() or not np.any(d, axis=1).all():
            raise ValueError(f"rays: expected (N, 3) finite non-zero directions, got {np.shape(rays)} {rays!r}")
        d = d / self.spacing  # index units
        dominant = np.argmax(np.abs(d), axis=1)
        def slopes(a: int) -> tuple[float, float]:
            mine = d[dominant == a]
            if len(mine) == 0:
                return (0.0, 0.0)
            t = np.clip((np.delete(mine, a, axis=1) / mine[:, a:a + 1]).mean(0), -1.0, 1.0)  # the rays' mean slopes
            q = np.round(t / SHEAR_QUANTUM) * SHEAR_QUANTUM + 0.0
            return (float(q[0]), float(q[1]))

        return (slopes(0), slopes(1), slopes(2))

    def slab_stack(self, step: float | None = None, rays: Sequence[Sequence[float]] | np.ndarray | None = None) -> np.ndarray:
        """The slab stack the ``"slabs"`` DRR method samples for ``step`` mm
        (:meth:`slab_step`), flat: per axis ``a`` a copy of the planes ``0, k, 2k, ...``
        along it (``k = round(step / spacing[a])``, up to the first at or past the last
        plane), each the mean over the ``k`` planes a sample stands for -- along the axis,
        or, for a view whose bone-frame ray directions are ``rays``, along the line of
        :meth:`slab_shear` (shear-warp: an oblique view then keeps an axis-parallel
        one's accuracy). Built once per planes-per-sample and shear and kept (read-only,
        about ``3 / k`` of the volume's memory each, the last :data:`SLAB_STACKS_KEPT`),
        so ``data`` is taken as immutable."""
        from . import _core

        step = self.slab_step(step)
        shear = self.slab_shear(rays)
        key = (tuple(max(1, int(step / s + 0.5)) for s in self.spacing), shear)
        with _SLABS_LOCK:
            stack = self._slabs.get(key)
            if stack is not None:
                self._slabs.move_to_end(key)
                return stack
        stack = _core.slab_stack(*self.core_args(), step=step, shear=shear)
        stack.flags.writeable = False
        with _SLABS_LOCK:
            self._slabs[key] = stack
            while len(self._slabs) > SLAB_STACKS_KEPT:
                self._slabs.popitem(last=False)
        return stack

    def block_mean(self, k: int) -> "Volume":
        """The mean over ``k^3`` voxel blocks (zero-padded at the far edges): voxels ``k``
        times larger over the same field; line integrals are preserved to first order."""
        k = int(k)
        if k < 1:
            raise ValueError(f"k: expected a block size >= 1, got {k}")
        if k == 1:
            return self
        pad = (-np.asarray(self.shape)) % k
        d = np.pad(self.data, [(0, int(p)) for p in pad])
        n = d.shape
        d = d.reshape(n[0] // k, k, n[1] // k, k, n[2] // k, k).mean(axis=(1, 3, 5), dtype=np.float64)
        return Volume(d.astype(np.float32), tuple(self.spacing * k), self.origin + (k - 1) / 2 * self.spacing)

    def __repr__(self) -> str:
        return f"Volume(shape={self.shape}, spacing={tuple(self.spacing)}, origin={tuple(np.round(self.origin, 3))})"
