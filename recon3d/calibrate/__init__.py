"""Subject calibration: segment scale factors, marker registration and poses, estimated jointly.

``calibrate(skeleton, marker_map, trials)`` returns a ``CalibrationResult`` (its ``skeleton()`` and
``marker_map`` fit the subject's trials); ``write_calibration`` writes the subject's URDF, map and
report.
"""

from .output import write_calibration
from .run import CalibrationOptions, CalibrationResult, ScaleOutOfRange, UnobservableSegment, calibrate

__all__ = [
    "CalibrationOptions",
    "CalibrationResult",
    "ScaleOutOfRange",
    "UnobservableSegment",
    "calibrate",
    "write_calibration",
]
