"""The 2 x 2 algebra the compiled kernels (numba) share, inlined where it is called.
This module imports numba: import it from kernel modules only."""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def inv_sym2(a: float, b: float, d: float) -> tuple[float, float, float, float]:
    """The inverse of the symmetric matrix [[a, b], [b, d]] as its entries (xx, xy, yy),
    and the matrix's determinant."""
    det = a * d - b * b
    return d / det, -b / det, a / det, det
