"""Run the solvers with one BLAS thread: all their matrices are small, so BLAS threads only add
synchronisation (several times slower on a busy machine) and compete for the caller's cores."""

from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable
from typing import ParamSpec, TypeVar

from threadpoolctl import ThreadpoolController

Params = ParamSpec("Params")
Result = TypeVar("Result")


# Modules that load a BLAS library of their own (scipy.special loads scipy's without scipy.linalg).
_OWN_BLAS = ("scipy.linalg", "scipy.special", "sklearn")


@functools.cache
def _controller_for(loaded: frozenset[str]) -> ThreadpoolController:
    """The BLAS libraries loaded while the modules ``loaded`` are imported."""
    return ThreadpoolController()


def _controller() -> ThreadpoolController:
    """The BLAS libraries loaded now: numpy's, and scipy's own OpenBLAS once scipy is imported (a
    controller made before that import would not limit it)."""
    return _controller_for(frozenset(m for m in _OWN_BLAS if m in sys.modules))


# The limits of the running ``one_blas_thread`` calls, innermost last, with their controller.
_active: list[tuple[contextlib.ExitStack, ThreadpoolController]] = []


def one_blas_thread(function: Callable[Params, Result]) -> Callable[Params, Result]:
    """Decorate ``function`` so that it runs with one BLAS thread."""

    @functools.wraps(function)
    def wrapper(*args: Params.args, **kwargs: Params.kwargs) -> Result:
        with contextlib.ExitStack() as stack:
            controller = _controller()
            stack.enter_context(controller.limit(limits=1, user_api="blas"))
            _active.append((stack, controller))
            try:
                return function(*args, **kwargs)
            finally:
                _active.pop()

    return wrapper


def limit_loaded() -> None:
    """Extend the running ``one_blas_thread`` limit to BLAS libraries loaded since it began (call
    after importing scipy inside a solver: scipy brings its own OpenBLAS, which would otherwise run
    with every core's threads until the call returns)."""
    if not _active:
        return
    stack, controller = _active[-1]
    now = _controller()
    if now is not controller:
        stack.enter_context(now.limit(limits=1, user_api="blas"))
        _active[-1] = (stack, now)
