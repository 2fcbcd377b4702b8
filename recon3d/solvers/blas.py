"""Run the solvers with one BLAS thread: all their matrices are small, so BLAS threads only add
synchronisation (several times slower on a busy machine) and compete for the caller's cores."""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from threadpoolctl import ThreadpoolController

Params = ParamSpec("Params")
Result = TypeVar("Result")


@functools.cache
def _controller_for(loaded: frozenset[str]) -> ThreadpoolController:
    """The BLAS libraries loaded while the modules ``loaded`` are imported."""
    return ThreadpoolController()


def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded now: numpy's, and scipy's own OpenBLAS once scipy is imported (a
    controller made before that import would not limit it)."""
    return _controller_for(frozenset(m for m in ("scipy.linalg", "sklearn") if m in sys.modules))


def one_blas_thread(function: Callable[Params, Result]) -> Callable[Params, Result]:
    """Decorate ``function`` so that it runs with one BLAS thread."""

    @functools.wraps(function)
    def wrapper(*args: Params.args, **kwargs: Params.kwargs) -> Result:
        with _controller().limit(limits=1, user_api="blas"):
            return function(*args, **kwargs)

    return wrapper
