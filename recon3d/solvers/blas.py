"""Run the solvers with one BLAS thread: all their matrices are small, so BLAS threads only add
synchronisation (several times slower on a busy machine) and compete for the caller's cores."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from threadpoolctl import ThreadpoolController

Params = ParamSpec("Params")
Result = TypeVar("Result")


@functools.cache
def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded (numpy's and scipy's)."""
    return ThreadpoolController()


def one_blas_thread(function: Callable[Params, Result]) -> Callable[Params, Result]:
    """Decorate ``function`` so that it runs with one BLAS thread."""

    @functools.wraps(function)
    def wrapper(*args: Params.args, **kwargs: Params.kwargs) -> Result:
        with _controller().limit(limits=1, user_api="blas"):
            return function(*args, **kwargs)

    return wrapper
