"""recon3d: marker-based motion reconstruction of constrained rigid-segment systems.

``import recon3d`` is light: the names below are imported on first use.

    model = recon3d.load_model("leg")
    result = recon3d.fit(model, positions, rate=100.0, method="smooth")   # (n, m, 3) metres
    result.q, result.columns, result.time, result.std, result.status, result.report
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# public name → module that defines it (imported on first access, PEP 562)
_EXPORTS = {
    "load_model": "api",
    "Model": "api",
    "fit": "api",
    "Fit": "api",
    "read_trial": "io",
    "Trial": "trial",
    "MarkerMap": "markers",
    "MarkerMatch": "preflight",
    "FrameStatus": "status",
    "GNSettings": "solvers.gauss_newton",
    "RobustSettings": "solvers.robust",
    "OnlineFilter": "solvers.ukf",
    "Belief": "solvers.ukf",
    "Recon3dError": "exceptions",
    "InputError": "exceptions",
    "ModelError": "exceptions",
    "MapError": "exceptions",
    "UnknownFrame": "exceptions",
    "UnknownJoint": "exceptions",
    "TrialError": "exceptions",
    "UnitError": "exceptions",
    "OutputError": "exceptions",
    "NoSolution": "exceptions",
}

__all__ = [
    "Belief",
    "Fit",
    "FrameStatus",
    "GNSettings",
    "InputError",
    "MapError",
    "MarkerMap",
    "MarkerMatch",
    "Model",
    "ModelError",
    "NoSolution",
    "OnlineFilter",
    "OutputError",
    "Recon3dError",
    "RobustSettings",
    "Trial",
    "TrialError",
    "UnitError",
    "UnknownFrame",
    "UnknownJoint",
    "__version__",
    "fit",
    "load_model",
    "read_trial",
]

if TYPE_CHECKING:
    from .api import Fit, Model, fit, load_model
    from .exceptions import (
        InputError,
        MapError,
        ModelError,
        NoSolution,
        OutputError,
        Recon3dError,
        TrialError,
        UnitError,
        UnknownFrame,
        UnknownJoint,
    )
    from .io import read_trial
    from .markers import MarkerMap
    from .preflight import MarkerMatch
    from .solvers.gauss_newton import GNSettings
    from .solvers.robust import RobustSettings
    from .solvers.ukf import Belief, OnlineFilter
    from .status import FrameStatus
    from .trial import Trial


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'recon3d' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
