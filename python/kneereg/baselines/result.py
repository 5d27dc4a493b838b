"""The outcome record of a peer's intensity registration (DiffDRR, nanodrr)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..geometry import Pose

__all__ = ["PeerResult"]


@dataclass
class PeerResult:
    """Outcome of a peer registration.

    Attributes:
        pose: bone -> camera estimate (kneereg convention).
        ncc: the similarity at the last step.
        steps: Adam steps taken.
        converged: the stop criterion ``ncc > stop_ncc`` was met.
        time: wall time (s), setup included.
        history: the similarity per step.
    """

    pose: Pose
    ncc: float
    steps: int
    converged: bool
    time: float
    history: list[float] = field(default_factory=list)
