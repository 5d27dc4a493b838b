"""The correspondence model: a 3-D and a 2-D encoder into one d-dimensional space.

The model also owns the geometry its 3-D encoder was trained with (grid size and
spacing; the grid is centred on the prepared bone's frame origin = the bone
centroid, see :mod:`kneereg.data.bone`), so registration prepares a CT exactly as
training did.

Example::

    >>> model = CorrespondenceModel(ModelConfig(grid_size=16, width3d=4, depth3d=2,
    ...                                         width2d=4, depth2d=2))
    >>> vol = torch.zeros(1, 1, 16, 16, 16)
    >>> pts = torch.zeros(2, 10, 3)
    >>> g, logit, f = model(vol, pts, torch.tensor([0, 0]), torch.rand(2, 1, 32, 32))
    >>> g.shape, logit.shape, f.shape
    (torch.Size([2, 16, 32, 32]), torch.Size([2, 1, 32, 32]), torch.Size([2, 10, 16]))
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from .encoder2d import Encoder2D
from .encoder3d import MU_WATER, Encoder3D, sample_point_features


#: Fields added after models had shipped, and their value that means "as before".
_NEUTRAL: dict[str, Any] = {"refine2d": 0}


@dataclass
class ModelConfig:
    """Architecture and the geometry the model expects (all saved with it)."""

    feature_dim: int = 16  # d, the shared embedding dimension
    width3d: int = 8  # 3-D U-Net channels at full grid resolution
    depth3d: int = 3  # 3-D U-Net down-sampling steps (grid_size % 2**depth3d == 0)
    width2d: int = 8  # 2-D U-Net channels at full image resolution
    depth2d: int = 4  # 2-D U-Net down-sampling steps (H, W % 2**depth2d == 0)
    refine2d: int = 0  # width of a second 2-D U-Net refining the pixel features (0: none)
    norm: str = "group"  # group | instance | batch | none
    normalize: bool = True  # L2-normalise pixel and point features (cosine similarity)
    grid_size: int = 32  # G: the 3-D encoder reads a (G, G, G) grid
    grid_spacing: float = 4.5  # mm per grid voxel (isotropic): a 144 mm box
    input_scale: float = MU_WATER  # attenuation that maps to 1 at the 3-D input
    bone: str = "femur"  # what the model was trained on (informational)
    extra: dict[str, Any] = field(default_factory=dict)  # free-form metadata

    def __post_init__(self) -> None:
        if self.grid_size % 2**self.depth3d:
            raise ValueError(
                f"grid_size ({self.grid_size}) must be divisible by 2**depth3d ({2**self.depth3d})"
            )
        if not self.grid_spacing > 0:
            raise ValueError(f"grid_spacing must be > 0 mm, got {self.grid_spacing!r}")

    def fingerprint(self) -> str:
        """The config as ``repr`` gives it, without the fields added later that sit at
        the value meaning "as before" (``refine2d=0``): a model made before a field
        existed keeps its fingerprint, and with it its calibrations."""
        keys = [f.name for f in dataclasses.fields(self) if not (f.name in _NEUTRAL and getattr(self, f.name) == _NEUTRAL[f.name])]
        return self._repr(type(self).__qualname__, keys)

    def embedding_fingerprint(self) -> str:
        """The fields the 3-D embedding depends on (grid, input scale, 3-D encoder)."""
        keys = ("feature_dim", "width3d", "depth3d", "norm", "normalize", "grid_size", "grid_spacing", "input_scale", "bone")
        return self._repr("ModelConfig3D", keys)

    def _repr(self, name: str, keys: Sequence[str]) -> str:
        """``name(key=value, ...)`` in the dataclass repr's format."""
        return f"{name}({', '.join(f'{k}={getattr(self, k)!r}' for k in keys)})"

    @property
    def grid_origin(self) -> float:
        """Bone-frame coordinate (mm, each axis) of grid voxel 0's centre: the grid is
        centred on the frame origin."""
        return -0.5 * (self.grid_size - 1) * self.grid_spacing


class CorrespondenceModel(nn.Module):
    """Both encoders plus their configuration.

    ``forward(volume, points, volume_index, image)``:

    * ``volume``: ``(U, 1, G, G, G)`` attenuation grids (1/mm) of U distinct bones;
    * ``points``: ``(B, N, 3)`` bone-frame points (mm) of each sample's bone;
    * ``volume_index``: ``(B,)`` int64, which of the U volumes sample b shows;
    * ``image``: ``(B, 1, H, W)`` radiographs / DRRs.

    Returns pixel features ``(B, d, H, W)``, foreground logits ``(B, 1, H, W)`` and
    point features ``(B, N, d)`` (unit-norm when ``config.normalize``). Several
    views of one bone share one 3-D encoder pass.
    """

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        c = self.config
        self.encoder3d = Encoder3D(c.feature_dim, c.width3d, c.depth3d, c.norm, c.input_scale)
        self.encoder2d = Encoder2D(c.feature_dim, c.width2d, c.depth2d, c.norm, c.refine2d)

    # -- the two halves, usable on their own (registration caches the 3-D side) --
    def prepare_ct(self, hu: Any, labels: Any, spacing: Any, origin: Any, bone: str | int | None = None, label_values: Any = None) -> Any:
        """The CT's bone cropped and resampled onto this model's grid, and that grid's
        ``(1, d, G, G, G)`` 3-D features (no gradient): ``(BoneSample, features)``.
        ``bone`` defaults to the model's; see :func:`kneereg.data.bone.prepare_bone`."""
        from ..data.bone import prepare_bone

        c = self.config
        sample = prepare_bone(hu, labels, spacing, origin, c.bone if bone is None else bone, grid_size=c.grid_size, grid_spacing=c.grid_spacing,
                              units="hu", label_values=label_values)
        device = next(self.parameters()).device
        with torch.no_grad():
            feat = self.encode_volume(torch.from_numpy(sample.grid)[None, None].to(device))
        return sample, feat

    def encode_volume(self, volume: Tensor) -> Tensor:
        """``(U, 1, G, G, G)`` -> feature volume ``(U, d, G, G, G)``."""
        g = self.config.grid_size
        if volume.ndim != 5 or tuple(volume.shape[1:]) != (1, g, g, g):
            raise ValueError(
                f"volume must be (U, 1, {g}, {g}, {g}) for this model; got {tuple(volume.shape)}"
            )
        return self.encoder3d(volume)

    def point_features(self, feat: Tensor, points: Tensor) -> Tensor:
        """Read ``(B, N, d)`` features at ``(B, N, 3)`` bone-frame points from ``(B, d, G, G, G)``."""
        c = self.config
        f = sample_point_features(feat, points, c.grid_origin, c.grid_spacing)  # (B, N, d)
        return F.normalize(f, dim=-1) if c.normalize else f

    def encode_image(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, 1, H, W)`` -> features ``(B, d, H, W)`` and foreground logits ``(B, 1, H, W)``."""
        g, logit = self.encoder2d(image)
        return (F.normalize(g, dim=1) if self.config.normalize else g), logit

    def forward(
        self, volume: Tensor, points: Tensor, volume_index: Tensor, image: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        b = image.shape[0]
        if points.ndim != 3 or points.shape[0] != b:
            raise ValueError(f"points must be (B={b}, N, 3); got {tuple(points.shape)}")
        if volume_index.shape != (b,):
            raise ValueError(f"volume_index must be (B={b},); got {tuple(volume_index.shape)}")
        if volume_index.numel() and not (0 <= int(volume_index.min()) and int(volume_index.max()) < volume.shape[0]):
            raise ValueError(f"volume_index values must lie in [0, {volume.shape[0]}); got {volume_index.tolist()}")
        feat = self.encode_volume(volume)  # (U, d, G, G, G)
        n = points.shape[1]
        order, feats = [], []
        for u in range(volume.shape[0]):
            sel = (volume_index == u).nonzero().flatten()  # samples showing volume u
            if sel.numel():
                pts = points[sel].reshape(1, -1, 3)  # (1, n_u * N, 3)
                feats.append(self.point_features(feat[u : u + 1], pts).view(sel.numel(), n, -1))
                order.append(sel)
        cat = torch.cat(feats)  # (B, N, d) in volume order
        point_feats = cat.new_empty(cat.shape).index_copy(0, torch.cat(order), cat)  # (B, N, d)
        pixel_feats, logit = self.encode_image(image)
        return pixel_feats, logit, point_feats

    # -- persistence --
    def save(self, path: str | os.PathLike[str], **meta: Any) -> None:
        """Write ``{"config", "state_dict", "meta"}`` with ``torch.save`` atomically."""
        payload = {
            "format": "kneereg-model-v1",
            "config": dataclasses.asdict(self.config),
            "state_dict": self.state_dict(),
            "meta": meta,
        }
        atomic_torch_save(payload, path)

    @classmethod
    def load(cls, path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> "CorrespondenceModel":
        """Load a model written by :meth:`save` or a training checkpoint of :mod:`kneereg.train`."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"model checkpoint not found: {path}")
        payload = torch.load(path, map_location=map_location, weights_only=False)
        if not isinstance(payload, dict) or "config" not in payload:
            raise ValueError(f"{path}: not a kneereg model checkpoint (no 'config')")
        cfg = payload["config"]
        if "model" in cfg and isinstance(cfg["model"], dict):  # a training checkpoint
            cfg = cfg["model"]
        state = payload.get("state_dict", payload.get("model"))
        if state is None:
            raise ValueError(f"{path}: no model weights ('state_dict' or 'model') in checkpoint")
        model = cls(ModelConfig(**cfg))
        model.load_state_dict(state)
        model.meta = payload.get("meta", {})  # type: ignore[assignment]
        return model


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save`` to ``path + '.tmp'``, fsync, then ``os.replace`` (never a torn file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
