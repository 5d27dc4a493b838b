"""DiffDRR's intensity registration (NCC + Adam) as the capture-range baseline.

The protocol of issue 7, built from DiffDRR's own classes
(``diffdrr.registration.Registration``, ``diffdrr.metrics``): Euler ZXY angles,
Adam with learning rates 0.1 rad (rotation) / 5 mm (translation), maximise NCC, stop
when NCC > 0.999 or after 250 steps; rotations are about the bone centroid (the
volume handed to DiffDRR is shifted so its world origin is the centroid -- DiffDRR
rotates about its world origin). Geometry goes through
:func:`kneereg.baselines.diffdrr.to_diffdrr`, so the DRR DiffDRR renders is the one
``kneereg.render_drr`` renders (pinned by ``tests/test_diffdrr.py``).

Needs the optional dependency ``diffdrr`` (``pip install "kneereg[dev]"``).

Example::

    >>> res = register_diffdrr(image, volume, init_pose, projector)   # doctest: +SKIP
    >>> res.pose, res.steps, res.ncc, res.time                         # doctest: +SKIP
"""

from __future__ import annotations

import time

import numpy as np

from .diffdrr import pose_from_diffdrr, to_diffdrr  # raises ImportError with the hint
from .protocol import PeerResult, adam_ncc

import torch  # noqa: E402  (diffdrr brings torch)
from diffdrr.metrics import GradientNormalizedCrossCorrelation2d, NormalizedCrossCorrelation2d  # noqa: E402
from diffdrr.registration import Registration  # noqa: E402

from ..geometry import Pose, Projector  # noqa: E402
from ..volume import Volume  # noqa: E402

__all__ = ["DiffDRRResult", "register_diffdrr"]


DiffDRRResult = PeerResult  # the outcome record both peers' registrations return


def _translate(c: np.ndarray) -> Pose:
    return Pose(np.eye(3), np.asarray(c, dtype=np.float64))


def register_diffdrr(
    image: np.ndarray,
    volume: Volume,
    init_pose: Pose,
    projector: Projector,
    *,
    lr_rotation: float = 0.1,
    lr_translation: float = 5.0,
    max_steps: int = 250,
    stop_ncc: float = 0.999,
    similarity: str = "ncc",
    centre: np.ndarray | None = None,
    patience: int | None = None,
) -> DiffDRRResult:
    """Register ``volume`` to ``image`` with DiffDRR (NCC + Adam), from ``init_pose``.

    Args:
        image: ``(H, W)`` radiograph, ``projector.shape``.
        volume: the bone's attenuation (1/mm) in the bone frame.
        init_pose: bone -> camera start.
        projector: detector geometry.
        lr_rotation, lr_translation: Adam learning rates (rad, mm).
        max_steps, stop_ncc: stop after ``max_steps`` or once NCC > ``stop_ncc``.
        similarity: ``"ncc"`` (the protocol) or ``"gradncc"`` (DiffDRR's gradient NCC).
        centre: rotation centre (bone frame, mm); default the attenuation-weighted
            centroid of ``volume``.
        patience: if given, also stop once the best NCC has not risen by 1e-4 for
            this many steps (a stall; *not* part of the protocol -- a compute-budget
            option for studies, where unconverged runs would otherwise take all 250).

    Returns:
        :class:`DiffDRRResult` with the pose in kneereg's convention.
    """
    t0 = time.perf_counter()
    img = np.asarray(image, dtype=np.float32)
    if img.shape != tuple(projector.shape):
        raise ValueError(f"image: shape {img.shape} differs from the projector's (H, W) = {projector.shape}")
    if centre is None:
        idx = np.argwhere(volume.data > 0)
        if len(idx) == 0:
            raise ValueError("volume: every voxel is zero")
        w = volume.data[tuple(idx.T)].astype(np.float64)
        centre = (volume.origin + idx * volume.spacing).T @ w / w.sum()
    c = np.asarray(centre, dtype=np.float64)
    # DiffDRR rotates about its world origin: make that the bone centroid
    shifted = Volume(volume.data, tuple(volume.spacing), volume.origin - c)
    start = init_pose @ _translate(c)  # shifted bone frame -> camera
    drr, pose_rt = to_diffdrr(shifted, start, projector)
    rot, xyz = pose_rt.convert("euler_angles", "ZXY")
    reg = Registration(drr, rot.clone(), xyz.clone(), parameterization="euler_angles", convention="ZXY")
    criterion = NormalizedCrossCorrelation2d() if similarity == "ncc" else GradientNormalizedCrossCorrelation2d()
    optimizer = torch.optim.Adam(
        [{"params": [reg._rotation], "lr": lr_rotation}, {"params": [reg._translation], "lr": lr_translation}],
        maximize=True,
    )
    target = torch.as_tensor(img)[None, None]  # (1, 1, H, W)
    history, steps, converged = adam_ncc(lambda: criterion(target, reg()).mean(), optimizer, max_steps, stop_ncc, patience)
    with torch.no_grad():
        est = pose_from_diffdrr(reg.pose)[0]
    pose = est @ _translate(-c)
    return DiffDRRResult(pose, history[-1], steps, converged, time.perf_counter() - t0, history)
