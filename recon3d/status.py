"""The state of one reconstructed frame, shared by the solvers, the fit, the reports and the filters."""

from __future__ import annotations

from enum import Enum


class FrameStatus(str, Enum):
    """Whether a frame has a solution. The values are the words the reports print.

    CONVERGED: solved. FAILED: the per-frame solve gave no solution (its reason is kept beside it).
    NOT_STARTED: the filter had not started yet (no three consecutive solved frames before it).
    """

    CONVERGED = "converged"
    FAILED = "failed"
    NOT_STARTED = "filter not started"

    def __str__(self) -> str:
        return self.value
