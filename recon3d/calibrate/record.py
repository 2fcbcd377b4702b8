"""``calibrate --rrd``: the static trial reconstructed by the generic and by the calibrated model, in
two 3-D views side by side (entity roots ``generic/`` and ``calibrated/``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..exceptions import Recon3dError
from ..kinematics import Kinematics
from ..model import Skeleton, load_skeleton
from ..pipeline import measured_in_map_order
from ..preflight import match_markers
from ..trial import Trial
from ..viz import APPLICATION_ID, load_geometry, log_reconstruction
from .run import CalibrationResult
from .start import PoseTracker


class _Prefixed:
    """A recording stream that logs every entity under ``prefix/``."""

    def __init__(self, rec: rr.RecordingStream, prefix: str) -> None:
        self.rec, self.prefix = rec, prefix

    def log(self, path: str, *args: object, **kwargs: object) -> None:
        self.rec.log(f"{self.prefix}/{path}", *args, **kwargs)

    def send_columns(self, path: str, *args: object, **kwargs: object) -> None:
        self.rec.send_columns(f"{self.prefix}/{path}", *args, **kwargs)


def record_calibration(result: CalibrationResult, static: Trial, urdf: Path, rrd: Path) -> None:
    """Write ``rrd`` (the caller makes it atomic): ``static`` fitted with the generic model (left)
    and the calibrated model written at ``urdf`` (right), every frame of the trial."""
    generic = result.scalable.skeleton
    calibrated = load_skeleton(urdf, root=generic.root)
    views = []
    rec = rr.RecordingStream(APPLICATION_ID)
    try:
        rec.save(rrd)
        rec.send_recording_name(f"{Path(static.source).stem} calibration")
        for prefix, skeleton, marker_map in (
                ("generic", generic, result.scalable.marker_map),
                ("calibrated", calibrated, result.marker_map)):
            kin = Kinematics(Skeleton(skeleton.model, skeleton.urdf, skeleton.root), marker_map)
            measured = measured_in_map_order(static, match_markers(marker_map.names, static))
            Q, _ = PoseTracker(kin, marker_map.weights, restarts=2).track(measured)
            log_reconstruction(_Prefixed(rec, prefix), kin, load_geometry(skeleton.urdf),
                               static.time, measured, np.asarray(Q))
            views.append(rrb.Spatial3DView(origin=f"{prefix}/world", name=f"{prefix} model"))
        rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(*views)))
        rec.flush()
        rec.disconnect()
    except (RuntimeError, OSError) as exc:
        raise Recon3dError(f"rerun could not record ({exc})") from None
