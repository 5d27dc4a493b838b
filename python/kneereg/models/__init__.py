"""Models: the 3-D and 2-D U-Net encoders and the correspondence model holding both."""

from .encoder2d import Encoder2D, standardize_images
from .encoder3d import MU_WATER, Encoder3D, sample_point_features
from .model import CorrespondenceModel, ModelConfig, atomic_torch_save
from .unet import UNet

__all__ = [
    "MU_WATER",
    "CorrespondenceModel",
    "Encoder2D",
    "Encoder3D",
    "ModelConfig",
    "UNet",
    "atomic_torch_save",
    "sample_point_features",
    "standardize_images",
]
