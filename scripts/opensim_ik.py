"""OpenSim inverse kinematics of a TRC trial on a model described by a JSON file (for bench.py).

    python opensim_ik.py MODEL.json TRIAL.trc OUT.json

Runs in an interpreter with ``opensim`` (4.6), not recon3d's: ``scripts/bench.py`` writes the JSON
(bodies = the Pinocchio joints of a recon3d model, their placements, axes, limits and markers),
this script builds the equivalent OpenSim model (a FreeJoint root, PinJoint / SliderJoint children
whose Z / X axis is the joint axis, clamped coordinates for the limits), then tracks every frame
with ``InverseKinematicsSolver`` (all marker weights 1). OUT.json gets the solved 1-dof coordinates
per frame (NaN rows for frames OpenSim could not solve), the model build time and the wall time of
the tracking loop alone.
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np
import opensim as osim


def euler_xyz(R: list[list[float]]) -> osim.Vec3:
    """Body-fixed X-Y-Z angles [rad] of a rotation matrix (OpenSim's frame orientation)."""
    b = math.asin(max(-1.0, min(1.0, R[0][2])))
    return osim.Vec3(math.atan2(-R[1][2], R[2][2]), b, math.atan2(-R[0][1], R[0][0]))


def build(spec: dict, path: str) -> osim.Model:
    """The OpenSim model of ``spec``, also printed to ``path``."""
    model = osim.Model()
    model.setName(spec["name"])
    bodies = {}
    for joint in spec["joints"]:
        body = osim.Body(joint["body"], 1.0, osim.Vec3(0), osim.Inertia(0.01, 0.01, 0.01))
        model.addBody(body)
        bodies[joint["body"]] = body
        parent = model.getGround() if joint["parent"] is None else bodies[joint["parent"]]
        xyz = osim.Vec3(*joint["xyz"])
        if joint["type"] == "free":
            j = osim.FreeJoint(joint["name"], parent, xyz, euler_xyz(joint["R"]), body,
                               osim.Vec3(0), osim.Vec3(0))
        else:
            # Offset frames whose Z (pin) or X (slider) axis is the joint axis.
            placement = np.array(joint["R"]) @ np.array(joint["axis_frame"])
            child = np.array(joint["axis_frame"]).tolist()
            kind = osim.PinJoint if joint["type"] == "revolute" else osim.SliderJoint
            j = kind(joint["name"], parent, xyz, euler_xyz(placement.tolist()), body,
                     osim.Vec3(0), euler_xyz(child))
            coordinate = j.upd_coordinates(0)
            coordinate.setName(joint["name"])
            if joint["limits"] is not None:
                coordinate.setRangeMin(joint["limits"][0])
                coordinate.setRangeMax(joint["limits"][1])
                coordinate.setDefaultClamped(True)
        model.addJoint(j)
    for marker in spec["markers"]:
        model.addMarker(osim.Marker(marker["name"], bodies[marker["body"]], osim.Vec3(*marker["xyz"])))
    model.finalizeConnections()
    model.printToXML(path)
    return model


def main() -> None:
    spec_path, trc_path, out_path = sys.argv[1:4]
    spec = json.load(open(spec_path))
    t0 = time.perf_counter()
    model = build(spec, spec_path.replace(".json", ".osim"))
    state = model.initSystem()
    markers = osim.MarkersReference(trc_path, osim.SetMarkerWeights())
    solver = osim.InverseKinematicsSolver(model, markers, osim.SimTKArrayCoordinateReference(),
                                          math.inf)
    solver.setAccuracy(spec.get("accuracy", 1e-5))
    times = list(markers.getValidTimeRange().get(i) for i in range(2))
    table = osim.TimeSeriesTableVec3(trc_path)
    frame_times = list(table.getIndependentColumn())
    names = [j["name"] for j in spec["joints"] if j["type"] != "free"]
    coordinates = [model.getCoordinateSet().get(n) for n in names]
    build_seconds = time.perf_counter() - t0
    q = np.full((len(frame_times), len(names)), np.nan)
    t0 = time.perf_counter()
    state.setTime(frame_times[0])
    solver.assemble(state)
    for k, t in enumerate(frame_times):
        state.setTime(t)
        try:
            solver.track(state)
        except RuntimeError:
            continue
        q[k] = [c.getValue(state) for c in coordinates]
    seconds = time.perf_counter() - t0
    json.dump({"names": names, "q": np.where(np.isnan(q), None, q).tolist(), "times": times,
               "build_seconds": build_seconds, "seconds": seconds, "frames": len(frame_times)},
              open(out_path, "w"))


if __name__ == "__main__":
    main()
