"""numba's ``njit`` for every compiled kernel of the package, with numba's BLAS check
kept from importing ``scipy.linalg``.

When numba first loads or compiles a kernel it imports ``numba.np.arraymath``, whose
check for a BLAS imports ``scipy.linalg``: 0.2 s of CPU, a fifth of an agent process's
start-up, paid by each of the 34 processes of a 32-robot run. No kernel here calls a
BLAS routine, so this module lets that check fail, once, unless ``scipy.linalg`` is
there already. All numba does with its answer is to let ``np.correlate`` and
``np.convolve`` loop instead of calling BLAS; ``np.dot`` and ``np.linalg`` still work
in a kernel (numba imports ``scipy.linalg`` when it compiles one).

It compiles with numpy's error model, not Python's: a float divided by zero gives an
infinity or NaN, as in numpy, where Python's model tests every division for a zero
divisor, to raise. No kernel divides by zero on purpose (each guards what it divides
by), and those tests keep LLVM from vectorising a loop that divides: the known-
association update's EKF loop (``agents.filter_kernels._ekf_known``) took 86 µs
with them against 54 µs without (100 particles, 12 observations). Every other
kernel gives the same results to the last digit either way.
"""

from __future__ import annotations

import sys
from typing import Any

from numba import njit as _numba_njit

BLAS_MODULE = "scipy.linalg.cython_blas"

if "scipy.linalg" not in sys.modules and "numba.np.arraymath" not in sys.modules:
    sys.modules[BLAS_MODULE] = None  # type: ignore[assignment]  # its import fails at once
    try:
        import numba.np.arraymath  # noqa: F401  (the check runs on its import)
    finally:
        del sys.modules[BLAS_MODULE]


def njit(*args: Any, **options: Any) -> Any:
    """``numba.njit`` with ``error_model="numpy"`` unless told otherwise."""
    options.setdefault("error_model", "numpy")
    return _numba_njit(*args, **options)


__all__ = ["njit"]
