"""The state of one reconstructed frame, shared by the solvers, the fit, the reports and the filters."""

from __future__ import annotations

from enum import Enum


class FrameStatus(str, Enum):
    """Whether a frame has a solution. The values are the words the reports print.

    CONVERGED: solved from the frame's markers (for the filters: their update, or before the filter
    starts the frame's Gauss–Newton solution). PREDICTED: a filter's estimate without any marker in
    the frame (the motion model's prediction, smoothed with the frames after it for ``smooth``;
    its covariance says how far it may be off). FAILED: the per-frame solve gave no solution (its
    reason is kept beside it). NOT_STARTED: no pose: the filter had no estimate (not started yet,
    or stopped after a gap without markers) and Gauss–Newton did not solve the frame.
    """

    CONVERGED = "converged"
    PREDICTED = "predicted"
    FAILED = "failed"
    NOT_STARTED = "filter not started"

    def __str__(self) -> str:
        return self.value
