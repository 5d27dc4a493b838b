"""The peers' intensity-registration protocol (issue 7): maximise NCC with Adam, stop
when NCC > ``stop_ncc`` or after ``max_steps``; and its outcome record. DiffDRR's and
nanodrr's adapters give it their own renderer, parameters and similarity."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from ..geometry import Pose

__all__ = ["PeerResult", "adam_ncc"]


def adam_ncc(score: Callable[[], Any], optimizer: Any, max_steps: int, stop_ncc: float, patience: int | None = None) -> tuple[list[float], int, bool]:
    """Run the protocol: each step evaluates ``score()`` (a torch scalar to maximise:
    the similarity of the target and the current render) and steps ``optimizer``
    (built with ``maximize=True``). ``patience``: also stop once the best score has not
    risen by 1e-4 for that many steps (a compute budget, not part of the protocol).
    Returns the score per step, the steps taken and whether ``stop_ncc`` was reached."""
    history: list[float] = []
    steps = 0
    for steps in range(1, max_steps + 1):
        optimizer.zero_grad()
        s = score()
        history.append(float(s.detach()))
        if history[-1] > stop_ncc:
            return history, steps, True
        if patience is not None and steps > patience and max(history[-patience:]) < max(history[:-patience]) + 1e-4:
            break
        s.backward()
        optimizer.step()
    return history, steps, False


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
