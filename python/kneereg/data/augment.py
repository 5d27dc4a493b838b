"""Domain randomisation of the 2-D input (training only; the 3-D side is untouched).

Applied to a DRR (line integrals, bone bright) in this order, each step with its
own probability and range, all drawn from one seeded ``numpy.random.Generator``:

1. **soft-tissue background**: a smooth limb-like profile (a soft cylinder along a
   near-vertical axis, attenuation ~ water x thickness) plus low-frequency noise,
   added to the line integrals (what a bone-only DRR lacks);
2. **quantum noise**: transmission ``I = I0 exp(-x)``, Poisson counts, back to
   ``-log(counts / I0)``;
3. **blur**: Gaussian, ``sigma`` px (focal spot / detector unsharpness);
4. **gamma and contrast**: ``x -> a * x_n ** gamma + b`` on the image scaled to [0, 1];
5. **electronic noise**: Gaussian, relative to the image's standard deviation;
6. **detector offsets**: a gain, an offset and a linear ramp (heel effect).

The model standardises every image (:func:`kneereg.models.standardize_images`),
so steps 4-6 matter through their non-linearity and noise, not their scale.

Example::

    >>> rng = np.random.default_rng(0)
    >>> out = augment_image(np.zeros((64, 64), np.float32), rng, AugmentConfig())
    >>> out.shape, out.dtype
    ((64, 64), dtype('float32'))
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class AugmentConfig:
    """Ranges are ``(low, high)`` for a uniform draw; ``p_*`` are probabilities."""

    enabled: bool = True  # False: augment_image returns the input unchanged
    p_background: float = 0.3  # add a soft-tissue background
    background_mm: tuple[float, float] = (60.0, 160.0)  # limb thickness at its centre, mm of water
    background_width: tuple[float, float] = (0.5, 1.2)  # limb width / image width
    background_texture: float = 0.15  # relative amplitude of low-frequency texture
    mu_water: float = 0.02  # 1/mm, to turn the thickness into a line integral
    p_poisson: float = 0.3
    photons: tuple[float, float] = (300.0, 5000.0)  # I0 per pixel (fewer = noisier)
    p_blur: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.2)  # px
    p_gamma: float = 0.3
    gamma: tuple[float, float] = (0.6, 1.6)
    contrast: tuple[float, float] = (0.7, 1.3)
    p_noise: float = 0.3
    noise_std: tuple[float, float] = (0.0, 0.05)  # x the image's standard deviation
    p_offset: float = 0.3
    offset: tuple[float, float] = (-0.2, 0.2)  # x the image's standard deviation
    ramp: tuple[float, float] = (-0.1, 0.1)  # end-to-end ramp, x the image's std

    def __post_init__(self) -> None:
        for name in ("p_background", "p_poisson", "p_blur", "p_gamma", "p_noise", "p_offset"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"augment.{name} must be a probability in [0, 1], got {p!r}")
        for name in ("background_mm", "background_width", "photons", "blur_sigma", "gamma", "contrast", "noise_std", "offset", "ramp"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"augment.{name} must be (low, high) with low <= high, got {(lo, hi)!r}")
        if self.photons[0] <= 0 or self.gamma[0] <= 0 or self.blur_sigma[0] < 0:
            raise ValueError(f"augment: photons and gamma must be > 0, blur_sigma >= 0; got {self.photons}, {self.gamma}, {self.blur_sigma}")


def _smooth_basis(n: int, k: int = 4) -> np.ndarray:
    """``(n, k)`` Gaussian bumps at ``k`` evenly spaced centres (rows sum to ~1)."""
    x = np.arange(n, dtype=np.float32)[:, None]
    centres = (np.arange(k, dtype=np.float32) + 0.5) * n / k
    b = np.exp(-0.5 * ((x - centres) / (0.5 * n / k)) ** 2)
    return (b / b.sum(1, keepdims=True) * np.sqrt(k / 2.0)).astype(np.float32)


def soft_tissue_background(shape: tuple[int, int], rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """A smooth ``(H, W)`` line-integral field: soft cylinder (chord-length profile)
    along a near-vertical axis with low-frequency texture."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)  # (H, W)
    angle = rng.uniform(-0.25, 0.25)  # rad from vertical
    cu = rng.uniform(0.3, 0.7) * w
    dist = (u - cu) * np.cos(angle) + (v - h / 2) * np.sin(angle)  # (H, W) px from the axis
    half = 0.5 * rng.uniform(*cfg.background_width) * w
    chord = np.sqrt(np.clip(1.0 - (dist / half) ** 2, 0.0, None))  # (H, W) in [0, 1]
    coarse = rng.normal(size=(4, 4)).astype(np.float32)
    texture = _smooth_basis(h) @ coarse @ _smooth_basis(w).T  # (H, W) smooth, ~unit variance
    thick = rng.uniform(*cfg.background_mm)
    field = thick * cfg.mu_water * chord * (1.0 + cfg.background_texture * texture)
    return np.clip(field, 0.0, None).astype(np.float32)


def augment_image(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Randomise one ``(H, W)`` DRR (line integrals); returns a new float32 array.

    Deterministic given ``rng``'s state; ``cfg.enabled=False`` returns a copy.
    """
    x = np.array(image, dtype=np.float32)  # (H, W)
    if x.ndim != 2:
        raise ValueError(f"image must be (H, W); got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("image contains NaN or inf")
    if not cfg.enabled:
        return x
    draws = rng.random(6)  # one coin per step, always drawn (stable streams)
    if draws[0] < cfg.p_background:
        x = x + soft_tissue_background(x.shape, rng, cfg)
    if draws[1] < cfg.p_poisson:
        i0 = rng.uniform(*cfg.photons)
        counts = rng.poisson(i0 * np.exp(-np.clip(x, 0.0, 30.0)))
        x = -np.log(np.maximum(counts, 0.5) / i0).astype(np.float32)
    if draws[2] < cfg.p_blur:
        sigma = rng.uniform(*cfg.blur_sigma)
        if sigma > 0:
            x = ndimage.gaussian_filter(x, sigma, mode="nearest")
    if draws[3] < cfg.p_gamma:
        lo, hi = float(x.min()), float(x.max())
        if hi > lo:
            xn = (x - lo) / (hi - lo)
            x = (rng.uniform(*cfg.contrast) * xn ** rng.uniform(*cfg.gamma)).astype(np.float32)
    std = float(x.std()) or 1.0
    if draws[4] < cfg.p_noise:
        x = x + rng.normal(0.0, rng.uniform(*cfg.noise_std) * std, size=x.shape).astype(np.float32)
    if draws[5] < cfg.p_offset:
        ramp = np.linspace(-0.5, 0.5, x.shape[0], dtype=np.float32)[:, None] * rng.uniform(*cfg.ramp) * std
        x = x + rng.uniform(*cfg.offset) * std + ramp
    return np.ascontiguousarray(x, dtype=np.float32)
