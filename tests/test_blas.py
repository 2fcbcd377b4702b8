"""The solvers' one-BLAS-thread guard covers every BLAS library loaded, numpy's and scipy's."""

from __future__ import annotations

import json
import os
import subprocess
import sys

_PROBE = """
import json
import numpy
from threadpoolctl import threadpool_info
from recon3d.solvers.blas import one_blas_thread

@one_blas_thread
def threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

before = threads()          # numpy's BLAS only: the guard is first used before scipy is imported
import scipy.linalg         # loads scipy's own OpenBLAS
print(json.dumps([before, threads()]))
"""


def test_blas_loaded_after_first_use_runs_one_thread() -> None:
    """A BLAS library loaded after the guard's first use (scipy's) is limited to one thread too."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env,
                         check=True)
    before, after = json.loads(out.stdout)
    assert before == [1]
    assert len(after) == 2 and after == [1, 1], after


_INSIDE = """
import json
import numpy
from threadpoolctl import threadpool_info
from recon3d.solvers.blas import one_blas_thread
from recon3d.solvers.unscented import chi2_quantile

def threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

@one_blas_thread
def solver():
    chi2_quantile(1e-6, numpy.array([3.0]))  # the first scipy import, inside the guarded call
    return threads()

print(json.dumps([solver(), threads()]))
"""


def test_blas_loaded_inside_a_guarded_call_runs_one_thread() -> None:
    """scipy's OpenBLAS, first loaded by a solver inside the guard (``scipy.special``), runs with
    one thread for the rest of that call, and the caller's setting is back after it."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", _INSIDE], capture_output=True, text=True, env=env,
                         check=True)
    inside, after = json.loads(out.stdout)
    assert inside == [1, 1], inside
    assert after == [2, 2], after
