"""kneereg: init-free 2D/3D registration of knee bones from one or two radiographs.

Dense learned 2D-3D correspondences (a 3D U-Net on the CT, a 2D U-Net on the
radiograph) followed by RANSAC-PnP, with a Rust core for DRR rendering, projection
labels and pose solving. Conventions: see :mod:`kneereg.geometry`.
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what the names below resolve to, for type checkers
    from ._core import __version__
    from .drr import render_drr, render_drr_labels
    from .geometry import Pose, Projector, canonical_view, sample_training_pose
    from .labels import positive_sets, project_points, sample_points
    from .pnp import PnPResult, solve_pnp, solve_pnp_multiview
    from .volume import Volume

# Names resolve on first use (PEP 562), so ``import kneereg`` -- and the command line's
# ``--help`` -- does not load numpy and the Rust core until something needs them.
_EXPORTS = {
    "__version__": "._core",
    "render_drr": ".drr",
    "render_drr_labels": ".drr",
    "Pose": ".geometry",
    "Projector": ".geometry",
    "canonical_view": ".geometry",
    "sample_training_pose": ".geometry",
    "positive_sets": ".labels",
    "project_points": ".labels",
    "sample_points": ".labels",
    "PnPResult": ".pnp",
    "solve_pnp": ".pnp",
    "solve_pnp_multiview": ".pnp",
    "Volume": ".volume",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'kneereg' has no attribute {name!r}")
    value = getattr(import_module(_EXPORTS[name], __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
