"""kneereg: init-free 2D/3D registration of knee bones from one or two radiographs.

Dense learned 2D-3D correspondences (a 3D U-Net on the CT, a 2D U-Net on the
radiograph) followed by RANSAC-PnP, with a Rust core for DRR rendering, projection
labels and pose solving. Conventions: see :mod:`kneereg.geometry`.
"""

from ._core import __version__
from .drr import render_drr, render_drr_labels
from .geometry import Pose, Projector, canonical_view, sample_training_pose
from .labels import positive_sets, project_points, sample_points
from .pnp import PnPResult, solve_pnp, solve_pnp_multiview
from .volume import Volume

__all__ = [
    "__version__",
    "PnPResult",
    "Pose",
    "Projector",
    "Volume",
    "canonical_view",
    "positive_sets",
    "project_points",
    "render_drr",
    "render_drr_labels",
    "sample_points",
    "sample_training_pose",
    "solve_pnp",
    "solve_pnp_multiview",
]
