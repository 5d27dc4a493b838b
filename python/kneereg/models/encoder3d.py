"""The 3-D encoder: a U-Net over a bone's attenuation grid -> a d-channel feature
volume, and trilinear reading of point features at bone-frame positions.

Grid convention (DESIGN.md "Bone frame"): a grid tensor ``feat[b, :, i, j, k]`` holds
the value at the *centre* of voxel ``(i, j, k)``, which sits at bone-frame position
``grid_origin + (i, j, k) * grid_spacing`` (mm). ``grid_sample`` with
``align_corners=True`` places normalised coordinate -1 on the centre of the first
voxel and +1 on the centre of the last one, which is exactly that convention; its
coordinate order is ``(x, y, z) = (W, H, D) = (k, j, i)``, i.e. the array axes reversed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .unet import UNet

#: Attenuation of water (1/mm); inputs are divided by it so water reads 1.
MU_WATER = 0.02


def _as_batched_vec(value: float | Sequence[float] | Tensor, batch: int, ref: Tensor, name: str) -> Tensor:
    """``value`` as a ``(B, 3)`` tensor on ``ref``'s device/dtype."""
    t = torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
    if t.ndim == 0:
        t = t.expand(3)
    if t.shape == (3,):
        t = t.expand(batch, 3)
    if t.shape != (batch, 3):
        raise ValueError(f"{name} must be a scalar, (3,) or (B={batch}, 3); got shape {tuple(t.shape)}")
    return t


def sample_point_features(
    feat: Tensor,
    points: Tensor,
    grid_origin: float | Sequence[float] | Tensor,
    grid_spacing: float | Sequence[float] | Tensor,
    padding_mode: str = "border",
) -> Tensor:
    """Trilinearly interpolate a feature volume at bone-frame points.

    Args:
        feat: ``(B, d, D0, D1, D2)`` feature volume; ``feat[b, :, i, j, k]`` is the
            feature at the centre of voxel ``(i, j, k)``.
        points: ``(B, N, 3)`` bone-frame points (mm).
        grid_origin: bone-frame position (mm) of voxel ``(0, 0, 0)``'s centre;
            scalar, ``(3,)`` or ``(B, 3)``.
        grid_spacing: voxel spacing (mm); scalar, ``(3,)`` or ``(B, 3)``.
        padding_mode: ``grid_sample`` padding for points outside the grid.

    Returns:
        ``(B, N, d)`` point features.

    Example::

        >>> feat = torch.arange(4.0).view(1, 1, 4, 1, 1).expand(1, 1, 4, 2, 2)
        >>> sample_point_features(feat, torch.tensor([[[1.5, 0.0, 0.0]]]), 0.0, 1.0)
        tensor([[[1.5000]]])
    """
    if feat.ndim != 5:
        raise ValueError(f"feat must be (B, d, D0, D1, D2); got shape {tuple(feat.shape)}")
    b = feat.shape[0]
    if points.ndim != 3 or points.shape[0] != b or points.shape[2] != 3:
        raise ValueError(f"points must be (B={b}, N, 3); got shape {tuple(points.shape)}")
    points = points.to(feat.dtype)
    origin = _as_batched_vec(grid_origin, b, points, "grid_origin")  # (B, 3)
    spacing = _as_batched_vec(grid_spacing, b, points, "grid_spacing")  # (B, 3)
    sizes = torch.tensor(feat.shape[2:], dtype=points.dtype, device=points.device)  # (3,)
    index = (points - origin[:, None]) / spacing[:, None]  # (B, N, 3) voxel index (i, j, k)
    norm = 2.0 * index / (sizes - 1).clamp(min=1) - 1.0  # (B, N, 3) in [-1, 1] inside
    grid = norm.flip(-1)[:, :, None, None, :]  # (B, N, 1, 1, 3) as (x, y, z) = (k, j, i)
    out = F.grid_sample(feat, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    return out[:, :, :, 0, 0].transpose(1, 2)  # (B, N, d)


class Encoder3D(nn.Module):
    """3-D U-Net: attenuation grid ``(B, 1, G, G, G)`` (1/mm) -> ``(B, d, G, G, G)``.

    The input is divided by ``input_scale`` (default ``MU_WATER``) so that water
    reads 1 and cortical bone about 2-3. Computation runs in the channels-last
    memory format (faster 3-D convolutions on CPU).

    Example::

        >>> enc = Encoder3D(feature_dim=16, width=4, depth=2)
        >>> enc(torch.zeros(1, 1, 16, 16, 16)).shape
        torch.Size([1, 16, 16, 16, 16])
    """

    def __init__(
        self,
        feature_dim: int = 16,
        width: int = 8,
        depth: int = 3,
        norm: str = "group",
        input_scale: float = MU_WATER,
    ) -> None:
        super().__init__()
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {feature_dim!r}")
        if not input_scale > 0:
            raise ValueError(f"input_scale must be > 0, got {input_scale!r}")
        self.input_scale = float(input_scale)
        self.unet = UNet(3, 1, width=width, depth=depth, norm=norm)
        self.head = nn.Conv3d(self.unet.out_channels, feature_dim, 1)
        self.feature_dim = feature_dim

    def forward(self, volume: Tensor) -> Tensor:
        if volume.ndim != 5 or volume.shape[1] != 1:
            raise ValueError(f"volume must be (B, 1, G0, G1, G2); got shape {tuple(volume.shape)}")
        x = (volume / self.input_scale).contiguous(memory_format=torch.channels_last_3d)
        y = self.head(self.unet(x))  # (B, d, G0, G1, G2)
        return y.contiguous()
