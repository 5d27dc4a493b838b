"""One U-Net, parameterised by spatial dimension (2-D radiographs, 3-D volumes).

The encoder halves the resolution ``depth`` times (stride-2 convolutions), doubling
the width each time up to ``max_width``; the decoder upsamples (bilinear/trilinear),
concatenates the skip connection and applies two convolutions. The output has the
input's spatial size (which must be divisible by ``2**depth``).

Example::

    >>> net = UNet(dims=2, in_channels=1, out_channels=16, width=8, depth=3)
    >>> net(torch.zeros(2, 1, 64, 64)).shape
    torch.Size([2, 8, 64, 64])
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

NORMS = ("group", "instance", "batch", "none")


def _conv(dims: int) -> type[nn.Module]:
    return nn.Conv2d if dims == 2 else nn.Conv3d


def make_norm(kind: str, dims: int, channels: int) -> nn.Module:
    """A normalisation layer by name: ``group`` (4 groups or fewer), ``instance``,
    ``batch`` or ``none``."""
    if kind == "group":
        groups = next(g for g in (4, 2, 1) if channels % g == 0)
        return nn.GroupNorm(groups, channels)
    if kind == "instance":
        cls = nn.InstanceNorm2d if dims == 2 else nn.InstanceNorm3d
        return cls(channels, affine=True)
    if kind == "batch":
        cls = nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d
        return cls(channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"norm must be one of {NORMS}, got {kind!r}")


class ConvBlock(nn.Sequential):
    """(conv 3 -> norm -> SiLU) x 2; the first convolution may stride by 2."""

    def __init__(self, dims: int, cin: int, cout: int, norm: str, stride: int = 1) -> None:
        conv = _conv(dims)
        super().__init__(
            conv(cin, cout, 3, stride=stride, padding=1, bias=norm == "none"),
            make_norm(norm, dims, cout),
            nn.SiLU(inplace=True),
            conv(cout, cout, 3, padding=1, bias=norm == "none"),
            make_norm(norm, dims, cout),
            nn.SiLU(inplace=True),
        )


class UNet(nn.Module):
    """A ``dims``-D U-Net returning the last decoder features at full resolution.

    Args:
        dims: 2 or 3.
        in_channels: input channels.
        width: channels at full resolution; level ``l`` has ``min(width * 2**l, max_width)``.
        depth: number of down-sampling steps (>= 1).
        norm: one of ``NORMS``.
        max_width: cap on the channel count.

    Shapes: input ``(B, in_channels, *S)`` with every size in ``S`` divisible by
    ``2**depth``; output ``(B, width, *S)`` (``self.out_channels == width``).
    """

    def __init__(
        self,
        dims: int,
        in_channels: int,
        width: int = 8,
        depth: int = 3,
        norm: str = "group",
        max_width: int = 128,
    ) -> None:
        super().__init__()
        if dims not in (2, 3):
            raise ValueError(f"dims must be 2 or 3, got {dims!r}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth!r}")
        if width < 1:
            raise ValueError(f"width must be >= 1, got {width!r}")
        if norm not in NORMS:
            raise ValueError(f"norm must be one of {NORMS}, got {norm!r}")
        self.dims = dims
        self.depth = depth
        widths = [min(width * 2**level, max_width) for level in range(depth + 1)]
        self.stem = ConvBlock(dims, in_channels, widths[0], norm)
        self.down = nn.ModuleList(
            ConvBlock(dims, widths[lv], widths[lv + 1], norm, stride=2) for lv in range(depth)
        )
        self.up = nn.ModuleList(
            ConvBlock(dims, widths[lv + 1] + widths[lv], widths[lv], norm)
            for lv in reversed(range(depth))
        )
        self.out_channels = widths[0]
        self._mode = "bilinear" if dims == 2 else "trilinear"

    def forward(self, x: Tensor) -> Tensor:
        spatial = x.shape[2:]
        factor = 2**self.depth
        if len(spatial) != self.dims or any(s % factor for s in spatial):
            raise ValueError(
                f"UNet({self.dims}-D, depth {self.depth}) needs input (B, C, *S) with every "
                f"size divisible by {factor}; got shape {tuple(x.shape)}"
            )
        skips = [self.stem(x)]  # (B, w0, *S)
        for block in self.down:
            skips.append(block(skips[-1]))  # (B, w_l, *S / 2**l)
        y = skips.pop()
        for block in self.up:
            skip = skips.pop()
            y = F.interpolate(y, size=skip.shape[2:], mode=self._mode, align_corners=False)
            y = block(torch.cat([y, skip], dim=1))  # (B, w_l, *S / 2**l)
        return y  # (B, w0, *S)
