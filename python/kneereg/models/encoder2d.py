"""The 2-D encoder: a U-Net over a radiograph -> a d-channel feature map at full
resolution plus a per-pixel foreground (confidence) logit.

An optional second U-Net (``refine_width > 0``) is stacked on the first: it reads the
image and the first U-Net's full-resolution features and adds a residual to the
pixel features. Its output convolution starts at zero, so a refiner added to a trained
encoder starts as exactly that encoder (the fine-tuning path that adds 2-D capacity).

Intensity normalisation happens inside the model: each image is standardised by
its own mean and standard deviation, so the absolute scale and offset (DRR line
integrals, 8/12/16-bit radiographs) do not matter. Polarity is not changed: inputs
are expected bone-bright, like a DRR (invert transmission images before).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .unet import UNet


def standardize_images(image: Tensor, eps: float = 1e-6) -> Tensor:
    """Per-image zero mean, unit standard deviation: ``(B, C, H, W) -> (B, C, H, W)``.

    A constant image maps to zeros.
    """
    flat = image.flatten(1)  # (B, C*H*W)
    mean = flat.mean(dim=1).view(-1, 1, 1, 1)  # (B, 1, 1, 1)
    std = flat.std(dim=1, unbiased=False).view(-1, 1, 1, 1)  # (B, 1, 1, 1)
    return (image - mean) / (std + eps)


class Encoder2D(nn.Module):
    """2-D U-Net: image ``(B, 1, H, W)`` -> features ``(B, d, H, W)``, logit ``(B, 1, H, W)``.

    ``H`` and ``W`` must be divisible by ``2**depth``.

    Example::

        >>> enc = Encoder2D(feature_dim=16, width=8, depth=3)
        >>> feats, logit = enc(torch.rand(2, 1, 64, 64))
        >>> feats.shape, logit.shape
        (torch.Size([2, 16, 64, 64]), torch.Size([2, 1, 64, 64]))
    """

    def __init__(
        self,
        feature_dim: int = 16,
        width: int = 16,
        depth: int = 4,
        norm: str = "group",
        refine_width: int = 0,
    ) -> None:
        super().__init__()
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {feature_dim!r}")
        if refine_width < 0:
            raise ValueError(f"refine_width must be >= 0 (0: no refiner), got {refine_width!r}")
        self.unet = UNet(2, 1, width=width, depth=depth, norm=norm)
        self.head = nn.Conv2d(self.unet.out_channels, feature_dim, 1)
        self.confidence = nn.Conv2d(self.unet.out_channels, 1, 1)
        self.feature_dim = feature_dim
        self.refiner: UNet | None = None
        if refine_width:
            self.refiner = UNet(2, 1 + self.unet.out_channels, width=refine_width, depth=depth, norm=norm, max_width=4 * refine_width)
            self.refine_head = nn.Conv2d(self.refiner.out_channels, feature_dim, 1)
            nn.init.zeros_(self.refine_head.weight)
            nn.init.zeros_(self.refine_head.bias)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        if image.ndim != 4 or image.shape[1] != 1:
            raise ValueError(f"image must be (B, 1, H, W); got shape {tuple(image.shape)}")
        x = standardize_images(image.float())  # (B, 1, H, W)
        y = self.unet(x)  # (B, w, H, W)
        feats = self.head(y)  # (B, d, H, W)
        if self.refiner is not None:
            feats = feats + self.refine_head(self.refiner(torch.cat([x, y], dim=1)))
        return feats, self.confidence(y)  # (B, d, H, W), (B, 1, H, W)
