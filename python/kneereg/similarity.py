"""Image similarities of the intensity refinement (:mod:`kneereg.refine`), as the feature
vectors whose inner product they are.

The radiograph holds all bones, soft tissue, noise and an unknown intensity mapping;
the DRR holds one bone. So the similarities are invariant to an
affine intensity change of either image: ``"ncc"`` (normalised cross-correlation of
the intensities), ``"gradncc"`` (mean NCC of the two image-gradient components, which
ignores smooth soft-tissue background) and ``"ncc+gradncc"`` (their mean). All are
computed over a mask: the user's ``mask`` and, by default, a region of interest around
the bone's projected silhouette (``roi_margin_mm``), fixed per pyramid level so the
objective does not change while a level is optimised. ``"lgradncc"`` (local gradient
NCC) first standardises each gradient component in a Gaussian window of
``local_sigma`` pixels (one value per level allowed), so it is invariant to a gain and
offset that vary smoothly across the image -- what a display map (gamma) and the soft
tissue do to the bone's contrast in a whole-knee radiograph, and what one global gain
cannot follow. Windows of 6 / 3 / 1.5 px are the registrar's default
(:data:`kneereg.register.REFINE_DEFAULTS`: the wide coarse windows keep capture range);
``"gradncc"`` stays :func:`~kneereg.refine.refine_pose`'s default for its widest capture
range from far user starts on bone-only images (measurements: docs/registration.md).
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
from scipy import ndimage

from . import _core

__all__ = ["SIMILARITIES", "Similarity", "similarity"]

Similarity = Literal["ncc", "gradncc", "ncc+gradncc", "lgradncc"]
SIMILARITIES: tuple[str, ...] = ("ncc", "gradncc", "ncc+gradncc", "lgradncc")

_EPS_STD = 1e-9  # a feature whose spread is below this (relative) is flat: no signal
# lgradncc: a window's variance is floored at (this x the feature's spread over the ROI)^2,
# so windows without structure (flat DRR outside the bone, noise-only image regions)
# are not blown up to unit variance
_LOCAL_FLOOR = 0.1


def _resample(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Area-average ``img`` (``(H, W)`` or a ``(B, H, W)`` batch) onto the
    ``Projector.scaled`` grid of ``shape`` (same field)."""
    H, W = img.shape[-2:]
    h, w = shape
    if (h, w) == (H, W):
        return img
    if H % h == 0 and W % w == 0:
        return img.reshape(*img.shape[:-2], h, H // h, w, W // w).mean(axis=(-3, -1))
    if img.ndim == 3:
        return np.stack([_resample(a, shape) for a in img])
    sy, sx = H / h, W / w
    sm = ndimage.gaussian_filter(img, (0.42 * sy, 0.42 * sx))  # ~ the box of one coarse pixel
    v = (np.arange(h) + 0.5) * sy - 0.5
    u = (np.arange(w) + 0.5) * sx - 0.5
    vv, uu = np.meshgrid(v, u, indexing="ij")
    return ndimage.map_coordinates(sm, [vv, uu], order=1, mode="nearest")


def _zscore(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise ``(x - mean) / ||x - mean||`` of ``(B, M)``; returns it and a (B,) flag
    that the row had any spread (a flat row gives zeros)."""
    xc = x - x.mean(axis=1, keepdims=True)
    n = np.linalg.norm(xc, axis=1)
    scale = np.abs(x).max(axis=1) * np.sqrt(x.shape[1]) + 1e-30
    ok = n > _EPS_STD * scale
    return xc / np.where(ok, n, 1.0)[:, None], ok


def _radius(sigma: float) -> int:
    """Pixels a Gaussian of ``sigma`` reaches: its taps' half-width, ``round(4 sigma)``
    (this module's, OpenCV's and the compiled core's truncation); 0 for no filter."""
    return int(4.0 * sigma + 0.5) if sigma > 0 else 0


def _gauss(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian filter of each image of a ``(B, h, w)`` batch (edges replicated, kernel
    truncated at 4 sigma): ``scipy.ndimage.gaussian_filter(x, (0, s, s), mode="nearest")``,
    computed by OpenCV with the batch as channels, 128 at a time (~5x faster; the filters were half of
    a local-NCC refinement's time)."""
    r = _radius(sigma)
    if r < 1:
        return x
    k = 2 * r + 1
    out = np.empty_like(x)
    for i in range(0, len(x), 128):  # the most channels OpenCV's Python binding takes here
        ch = np.ascontiguousarray(np.moveaxis(x[i : i + 128], 0, -1))
        f = cv2.GaussianBlur(ch, (k, k), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)
        out[i : i + 128] = np.moveaxis(f.reshape(ch.shape), -1, 0)
    return out


def _local_standardize(x: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """``(x - mean_w) / std_w`` of a ``(B, h, w)`` batch, mean and variance in a Gaussian
    window of ``sigma`` pixels, the variance floored at ``(_LOCAL_FLOOR * std over mask)^2``."""
    mu = _gauss(x, sigma)
    var = np.maximum(_gauss(x * x, sigma) - mu * mu, 0.0)
    floor = _LOCAL_FLOOR**2 * x[:, mask].var(axis=1)[:, None, None]
    tiny = 1e-300 if x.dtype == np.float64 else float(np.finfo(x.dtype).tiny)  # keeps 0 / 0 out of flat windows
    return (x - mu) / np.sqrt(var + floor + tiny)


class _Features:
    """Maps a batch of images ``(B, h, w)`` to weighted z-scored feature vectors whose
    inner product with the target's is the similarity (see the module doc).

    ``compiled``: run the compiled core's fused version (``_core.similarity_features``:
    filters in float32, z-scores in float64), several times faster for similarities
    within ~1e-7 of the reference -- the refinement's. Else numpy / OpenCV compute them
    here, the filters in ``dtype`` (float64: the reference, :func:`similarity`). A
    call's ``psf`` first blurs the images like the detector (of the photon counts
    ``exp(-x)`` when ``psf_counts``): the DRR side's model of the radiograph."""

    def __init__(self, similarity: str, mask: np.ndarray, blur: float, weight: float, local_sigma: float = 2.0, dtype: type = np.float64, compiled: bool = False):
        self.kinds = {"ncc": ["i"], "gradncc": ["gx", "gy"], "ncc+gradncc": ["i", "gx", "gy"], "lgradncc": ["gx", "gy"]}[similarity]
        self.local_sigma = local_sigma if similarity == "lgradncc" else 0.0
        if similarity == "ncc+gradncc":
            self.weights = [np.sqrt(0.5), np.sqrt(0.25), np.sqrt(0.25)]
        else:
            self.weights = [np.sqrt(1.0 / len(self.kinds))] * len(self.kinds)
        self.weights = [w * weight for w in self.weights]
        self.mask = mask
        self.blur = blur
        self.dtype = dtype
        self.compiled = compiled
        self._core_args = (np.ascontiguousarray(mask, dtype=bool), self.kinds, [float(w) for w in self.weights],
                           float(blur), float(self.local_sigma), _LOCAL_FLOOR)

    def reach(self, psf: float = 0.0) -> int:
        """How far (pixels along rows and columns) a mask pixel's features read the
        image, with the detector blur ``psf``: the Gaussians' half-widths and the
        gradient's neighbour. Pixels farther from the mask than this do not matter."""
        grad = any(k != "i" for k in self.kinds)
        return _radius(psf) + _radius(self.blur) + int(grad) + _radius(self.local_sigma)

    def __call__(self, imgs: np.ndarray, psf: float = 0.0, psf_counts: bool = True) -> tuple[np.ndarray, np.ndarray]:
        if self.compiled:
            return _core.similarity_features(np.ascontiguousarray(imgs, dtype=np.float64), *self._core_args, float(psf), bool(psf_counts))
        x = imgs.astype(self.dtype)
        if psf > 0:
            x = -np.log(_gauss(np.exp(-x), psf)) if psf_counts else _gauss(x, psf)
        if self.blur > 0:
            x = _gauss(x, self.blur)
        parts, ok = [], np.ones(len(x), dtype=bool)
        for kind, wgt in zip(self.kinds, self.weights):
            m = x if kind == "i" else np.gradient(x, axis=2 if kind == "gx" else 1)
            if self.local_sigma > 0:
                m = _local_standardize(m, self.mask, self.local_sigma)
            z, good = _zscore(np.asarray(m[:, self.mask], dtype=np.float64))  # (B, M)
            parts.append(wgt * z)
            ok &= good
        return np.concatenate(parts, axis=1), ok


def _check_local_sigma(sigma: float) -> float:
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"local_sigma: expected a window size > 0 (pixels), got {sigma!r}")
    return float(sigma)


def similarity(
    image: np.ndarray,
    drr: np.ndarray,
    kind: str = "ncc",
    mask: np.ndarray | None = None,
    blur: float = 0.0,
    local_sigma: float = 2.0,
) -> float:
    """The similarity :func:`refine_pose` maximises, of one ``(H, W)`` image pair.

    Invariant to ``a * image + b`` (a > 0). NaN when either image is flat on ``mask``.
    """
    if kind not in SIMILARITIES:
        raise ValueError(f"kind: expected one of {SIMILARITIES}, got {kind!r}")
    a, b = np.asarray(image, dtype=np.float64), np.asarray(drr, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2:
        raise ValueError(f"image, drr: expected two (H, W) arrays of one shape, got {a.shape} and {b.shape}")
    m = np.ones(a.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    feats = _Features(kind, m, blur, 1.0, _check_local_sigma(local_sigma))
    fa, oka = feats(a[None])
    fb, okb = feats(b[None])
    if not (oka[0] and okb[0]):
        return float("nan")
    return float(fa[0] @ fb[0])
