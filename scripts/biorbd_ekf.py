"""biorbd's extended Kalman filter (``KalmanReconsMarkers``) on a trial, run by ``bench_filter.py``
in an interpreter that has biorbd (``--biorbd-python``, default /work/venv-peers/bin/python).

    python scripts/biorbd_ekf.py IN.npz OUT.npz

IN.npz holds ``biomod`` (the model's text), ``positions`` (n, m, 3) [m] in the model's marker order
(NaN = missing) and ``rate`` [Hz]. OUT.npz gets ``q`` (n, nQ), ``seconds`` (the filter loop alone,
CPU time of this process) and ``markers_check`` (the model's markers at a test configuration, for
the caller to compare with its own kinematics).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import biorbd
import numpy as np


def main() -> None:
    data = np.load(sys.argv[1])
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.bioMod"
        path.write_text(str(data["biomod"]))
        model = biorbd.Model(str(path))
    positions = np.asarray(data["positions"], dtype=float)
    check = np.array([m.to_array() for m in model.markers(np.asarray(data["q_check"], dtype=float))])
    kalman = biorbd.KalmanReconsMarkers(model, biorbd.KalmanParam(float(data["rate"])))
    q = biorbd.GeneralizedCoordinates(model)
    qdot = biorbd.GeneralizedVelocity(model)
    qddot = biorbd.GeneralizedAcceleration(model)
    out = np.empty((len(positions), model.nbQ()))
    frames = positions.reshape(len(positions), -1)
    t0 = time.process_time()
    for k, frame in enumerate(frames):
        kalman.reconstructFrame(model, frame, q, qdot, qddot)
        out[k] = q.to_array()
    seconds = time.process_time() - t0
    np.savez(sys.argv[2], q=out, seconds=seconds, markers_check=check)


if __name__ == "__main__":
    main()
