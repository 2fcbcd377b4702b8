"""A fit of an imported model as OpenSim coordinates: the names, order and units of the .osim
(degrees for rotations in a .mot), the ground–pelvis coordinates recovered from the free flyer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..exceptions import Recon3dError


def import_info(urdf: str | Path) -> dict | None:
    """The ``NAME.import.json`` beside an imported ``NAME.urdf``, or None for other models."""
    path = Path(urdf).with_suffix(".import.json")
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise Recon3dError(f"{path}: not a readable import report ({exc})") from None


def _root_coordinates(root: dict, xyzquat: np.ndarray) -> dict[str, np.ndarray]:
    """The root joint's coordinates from free-flyer poses (n, 7): X_FM = X_GF⁻¹ X_G,pelvis X_PM,
    its rotation split into the joint's own three body-fixed axis rotations, its translation
    into the translation axes."""
    F = pin.SE3(np.array(root["parent_offset"]))
    M = pin.SE3(np.array(root["child_offset"]))
    C = np.array([r["axis"] for r in root["rotations"]]).T
    B = np.array([t["axis"] for t in root["translations"]]).T
    sign = float(np.sign(np.linalg.det(C)))
    n = len(xyzquat)
    angles, trans = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    for k, row in enumerate(xyzquat):
        if not np.isfinite(row).all():
            continue
        X = F.inverse() * pin.XYZQUATToSE3(row) * M
        # With C = [a1 a2 a3] orthonormal, Cᵀ R(a1,θ1) R(a2,θ2) R(a3,θ3) C = Rx(sθ1) Ry(sθ2) Rz(sθ3).
        R = C.T @ X.rotation @ C
        b = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
        a = np.arctan2(-R[1, 2], R[2, 2])
        c = np.arctan2(-R[0, 1], R[0, 0])
        angles[k] = sign * np.array([a, b, c])
        trans[k] = np.linalg.solve(B, X.translation)
    ok = np.isfinite(angles).all(axis=1)
    angles[ok] = np.unwrap(angles[ok], axis=0)
    out = {r["coordinate"]: angles[:, i] for i, r in enumerate(root["rotations"])}
    out.update({t["coordinate"]: trans[:, i] for i, t in enumerate(root["translations"])})
    return out


def opensim_coordinates(
    info: dict, q_names: list[str], Q: np.ndarray
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Every OpenSim coordinate of the model along ``Q`` (n, nq): names in the .osim's order,
    values (n, k) [rad or m] (a locked coordinate at its default), True where rotational."""
    column = {name: i for i, name in enumerate(q_names)}
    root = {}
    if info.get("root_joint") and info["root"] == "free":
        ff = [column[f"root_joint:{c}"] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        root = _root_coordinates(info["root_joint"], Q[:, ff])
    names, values, rotational = [], [], []
    failed = ~np.isfinite(Q).all(axis=1)
    for c in info["coordinates"]:
        if c["name"] in root:
            v = root[c["name"]]
        elif c["urdf_joint"] in column:
            v = Q[:, column[c["urdf_joint"]]].copy()
        elif c["locked"]:
            v = np.where(failed, np.nan, c["default"])
        else:
            raise Recon3dError(f"coordinate {c['name']}: joint {c['urdf_joint']!r} not in the model")
        names.append(c["name"])
        values.append(v)
        rotational.append(c["motion"] == "rotational")
    return names, np.column_stack(values), np.array(rotational)


def configuration(
    info: dict, q_names: list[str], names: list[str], values: np.ndarray, couplings: tuple = ()
) -> np.ndarray:
    """The inverse of :func:`opensim_coordinates`: configurations (n, nq) from OpenSim coordinate
    ``values`` (n, k) [rad or m] named ``names``; coupled joints from ``couplings`` (the map's)."""
    column = {name: i for i, name in enumerate(q_names)}
    given = {name: values[:, i] for i, name in enumerate(names)}
    n = len(values)
    Q = np.zeros((n, len(q_names)))
    for c in info["coordinates"]:
        if c["urdf_joint"] in column and c["name"] in given:
            Q[:, column[c["urdf_joint"]]] = given[c["name"]]
    root = info.get("root_joint")
    if root and info["root"] == "free":
        F = pin.SE3(np.array(root["parent_offset"]))
        M = pin.SE3(np.array(root["child_offset"]))
        ff = [column[f"root_joint:{c}"] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        for k in range(n):
            X = pin.SE3.Identity()
            for t in root["translations"]:
                X = X * pin.SE3(np.eye(3), np.array(t["axis"]) * given[t["coordinate"]][k])
            for r in root["rotations"]:
                X = X * pin.SE3(
                    pin.AngleAxis(given[r["coordinate"]][k], np.array(r["axis"])).matrix(), np.zeros(3)
                )
            Q[k, ff] = pin.SE3ToXYZQUAT(F * X * M.inverse())
    for cp in couplings:
        Q[:, column[cp.joint]] = [cp.function.value(x) for x in Q[:, column[cp.of]]]
    return Q
