"""biorbd inverse kinematics of a marker trial on a model described by a JSON file (for bench.py).

    python biorbd_ik.py MODEL.json MARKERS.npy OUT.json

Runs in an interpreter with ``biorbd`` (1.12), not recon3d's: ``scripts/bench_speed.py`` writes the
JSON (the model spec also given to ``opensim_ik.py``: bodies = the Pinocchio joints, placements,
axes, limits, markers in their joint's frame) and the markers [m] in spec order, (n, m, 3), NaN =
missing. This script writes the equivalent .bioMod (``biomod``: a root segment with translations
and rotations xyz, one segment per 1-dof joint whose local z (revolute) or x (prismatic) axis is
the joint axis, the limits as ``rangesQ``) and runs ``biorbd.InverseKinematics`` (scipy
``least_squares`` per frame on the markers seen: bounded trust-region from mid-range on the first
frame, Levenberg–Marquardt from the previous frame after). OUT.json gets the 1-dof coordinates per
frame, the model build time and the wall time of ``solve`` alone.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT_RANGE_M = 10.0  # root translation range [m] (bounds of the first frame only)


def _matrix(rotation: np.ndarray, translation: np.ndarray) -> str:
    """A bioMod ``RT`` block (RTinMatrix 1): the 4 × 4 homogeneous matrix, row by row."""
    rt = np.eye(4)
    rt[:3, :3], rt[:3, 3] = rotation, translation
    return "\n".join("        " + " ".join(f"{v:.17g}" for v in row) for row in rt)


def biomod(spec: dict) -> str:
    """The .bioMod text of ``spec``. A joint's segment frame is its Pinocchio joint frame turned by
    ``axis_frame`` (whose column 2 / 0 is the joint axis), so a child's placement and a marker's
    position are expressed in it as ``axis_frameᵀ · (placement or position)``."""
    axis = {}  # joint name -> the axis frame of its segment (identity for the root)
    body_joint = {j["body"]: j["name"] for j in spec["joints"]}
    lines = ["version 4", ""]
    for joint in spec["joints"]:
        frame = np.eye(3) if joint["type"] == "free" else np.array(joint["axis_frame"])
        axis[joint["name"]] = frame
        parent = None if joint["parent"] is None else body_joint[joint["parent"]]
        turn = np.eye(3) if parent is None else axis[parent].T
        rotation = turn @ np.array(joint["R"]) @ frame
        translation = turn @ np.array(joint["xyz"])
        lines += [f"segment {joint['name']}"]
        if parent is not None:
            lines += [f"    parent {parent}"]
        lines += ["    RTinMatrix 1", "    RT", _matrix(rotation, translation)]
        if joint["type"] == "free":
            lines += ["    translations xyz", "    rotations xyz", "    rangesQ"]
            lines += [f"        {-ROOT_RANGE_M} {ROOT_RANGE_M}"] * 3
            lines += [f"        {-math.pi} {math.pi}"] * 3
        else:
            dof = "rotations z" if joint["type"] == "revolute" else "translations x"
            low, high = joint["limits"] or (-math.pi, math.pi)
            lines += [f"    {dof}", "    rangesQ", f"        {low!r} {high!r}"]
        lines += ["    mass 1", "    com 0 0 0", "endsegment", ""]
    for marker in spec["markers"]:
        name = body_joint[marker["body"]]
        position = axis[name].T @ np.array(marker["xyz"])
        lines += [f"marker {marker['name']}", f"    parent {name}",
                  "    position " + " ".join(f"{v:.17g}" for v in position), "endmarker", ""]
    return "\n".join(lines)


def main() -> None:
    spec_path, markers_path, out_path = sys.argv[1:4]
    import biorbd

    spec = json.loads(Path(spec_path).read_text())
    t0 = time.perf_counter()
    model_path = Path(spec_path).with_suffix(".bioMod")
    model_path.write_text(biomod(spec))
    model = biorbd.Model(str(model_path))
    markers = np.load(markers_path)  # (n, m, 3) [m]
    ik = biorbd.InverseKinematics(model, np.ascontiguousarray(markers.transpose(2, 1, 0)))
    build_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # it prints every 100th frame
        q = ik.solve("lm")
    seconds = time.perf_counter() - t0
    # q index of each 1-dof joint: 6 for the root, then one per joint in spec order.
    names = [j["name"] for j in spec["joints"] if j["type"] != "free"]
    first = 6 if spec["joints"][0]["type"] == "free" else 0
    solved = np.array([sol.success for sol in ik.list_sol])
    values = q[first : first + len(names)].T.copy()
    values[~solved] = np.nan
    json.dump({"names": names, "q": np.where(np.isnan(values), None, values).tolist(),
               "build_seconds": build_seconds, "seconds": seconds, "frames": int(len(markers)),
               "failed": int((~solved).sum()), "biorbd": biorbd.__version__},
              open(out_path, "w"))


if __name__ == "__main__":
    main()
