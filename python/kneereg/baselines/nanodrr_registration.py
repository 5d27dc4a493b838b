"""nanodrr's intensity registration (its ``Registration`` module, NCC + Adam) as the
refinement peer.

The same protocol as :mod:`kneereg.baselines.diffdrr_registration` (Adam 0.1 rad /
5 mm, maximise NCC, stop when NCC > 0.999 or after 250 steps), with nanodrr's own
parts: :class:`nanodrr.registration.Registration` (an ``so3_log`` perturbation about
the volume's isocentre, as nanodrr parameterises it) and
:class:`nanodrr.metrics.NormalizedCrossCorrelation2d`. Geometry goes through
:func:`kneereg.baselines.nanodrr.to_nanodrr` (pinned by ``tests/test_nanodrr.py``).

Needs the optional dependency ``nanodrr`` (``pip install "kneereg[dev]"``).
"""

from __future__ import annotations

import time

import numpy as np

from .nanodrr import pose_from_nanodrr, to_nanodrr  # raises ImportError with the hint

import torch  # noqa: E402  (nanodrr brings torch)
from nanodrr.metrics import GradientNormalizedCrossCorrelation2d, NormalizedCrossCorrelation2d  # noqa: E402
from nanodrr.registration import Registration  # noqa: E402

from ..geometry import Pose, Projector  # noqa: E402
from .protocol import PeerResult, adam_ncc  # noqa: E402
from ..volume import Volume  # noqa: E402

__all__ = ["PeerResult", "register_nanodrr"]


def register_nanodrr(
    image: np.ndarray,
    volume: Volume,
    init_pose: Pose,
    projector: Projector,
    *,
    lr_rotation: float = 0.1,
    lr_translation: float = 5.0,
    max_steps: int = 250,
    stop_ncc: float = 0.999,
    n_samples: int = 128,
    similarity: str = "ncc",
    patience: int | None = None,
) -> PeerResult:
    """Register ``volume`` to ``image`` with nanodrr (NCC + Adam), from ``init_pose``.

    Args:
        image: ``(H, W)`` radiograph, ``projector.shape``.
        volume: the bone's attenuation (1/mm) in the bone frame.
        init_pose: bone -> camera start.
        projector: detector geometry.
        lr_rotation, lr_translation: Adam learning rates (rad, mm).
        max_steps, stop_ncc: stop after ``max_steps`` or once NCC > ``stop_ncc``.
        n_samples: samples per ray (nanodrr's accuracy / speed knob; 128 is within
            rel. L1 5e-3 of its converged image on knee and chest CT, ``benchmarks/drr.py``).
        similarity: ``"ncc"`` (the protocol) or ``"gradncc"`` (nanodrr's gradient NCC).
        patience: also stop once the best NCC has not risen by 1e-4 for this many steps
            (a compute budget, not the protocol; :func:`~kneereg.baselines.protocol.adam_ncc`).

    Returns:
        the outcome (pose in kneereg's convention, last NCC, steps, time).
    """
    t0 = time.perf_counter()
    img = np.asarray(image, dtype=np.float32)
    if img.shape != tuple(projector.shape):
        raise ValueError(f"image: shape {img.shape} differs from the projector's (H, W) = {projector.shape}")
    if similarity not in ("ncc", "gradncc"):
        raise ValueError(f"similarity: expected 'ncc' or 'gradncc', got {similarity!r}")
    subject, drr, rt_inv = to_nanodrr(volume, init_pose, projector)
    reg = Registration(subject, rt_inv, drr.k_inv, drr.sdd, drr.height, drr.width)
    criterion = NormalizedCrossCorrelation2d() if similarity == "ncc" else GradientNormalizedCrossCorrelation2d()
    optimizer = torch.optim.Adam([{"params": [reg._rot], "lr": lr_rotation}, {"params": [reg._xyz], "lr": lr_translation}], maximize=True)
    target = torch.as_tensor(img)[None, None]  # (1, 1, H, W)
    history, steps, converged = adam_ncc(lambda: criterion(target, reg(n_samples=n_samples)).mean(), optimizer, max_steps, stop_ncc, patience)
    with torch.no_grad():
        pose = pose_from_nanodrr(reg.pose)[0]
    return PeerResult(pose, history[-1], steps, converged, time.perf_counter() - t0, history)
