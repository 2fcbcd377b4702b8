"""Shared fixtures: the bundled leg model, its marker map and kinematics (no external data)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from recon3d.io import write_c3d, write_trc
from recon3d.kinematics import Kinematics
from recon3d.markers import load_marker_map
from recon3d.model import load_skeleton, models_dir
from recon3d.synthetic import simulate, walking_motion


@pytest.fixture(scope="session")
def leg():
    """(skeleton, marker map, kinematics) of ``models/leg.urdf`` with a free-flyer root."""
    skeleton = load_skeleton(models_dir() / "leg.urdf")
    marker_map = load_marker_map(models_dir() / "leg.yaml")
    return skeleton, marker_map, Kinematics(skeleton, marker_map)


@pytest.fixture(scope="session")
def walk(leg, tmp_path_factory):
    """A 1 s leg trial with 2 mm noise as C3D (mm) and TRC (mm) in a folder of its own: (folder,
    trial, truth)."""
    skeleton, _, kin = leg
    folder = tmp_path_factory.mktemp("walk")
    truth = walking_motion(skeleton, 1.0, 100.0, seed=3)
    sim = simulate(kin, truth, 100.0, noise_m=0.002, seed=3)
    write_c3d(folder / "walk.c3d", sim.trial.labels, sim.trial.time, sim.trial.positions)
    write_trc(folder / "walk.trc", sim.trial.labels, sim.trial.time, sim.trial.positions)
    return folder, sim.trial, truth


def crlb_std(
    kin: Kinematics,
    truth: np.ndarray,
    positions: np.ndarray,
    sigma: float,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Per-coordinate Cramér–Rao bound [rad or m]: sqrt of the frame-average of σ²(JᵀWJ)⁻¹,
    J the visible markers' Jacobian at the true configuration of each frame."""
    w = np.ones(kin.n_markers) if weights is None else weights
    variances = []
    for q, z in zip(truth, positions, strict=True):
        visible = np.all(np.isfinite(z), axis=1)
        J = (kin.evaluate(q).marker_jacobian * (np.sqrt(w) * visible)[:, None, None]).reshape(
            -1, kin.nv
        )
        variances.append(np.diag(np.linalg.inv(J.T @ J)))
    return sigma * np.sqrt(np.mean(variances, axis=0))


def tangent_errors(model: pin.Model, truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """``difference(truth, estimate)`` per frame, (n, nv)."""
    return np.array([pin.difference(model, a, b) for a, b in zip(truth, estimate, strict=True)])
