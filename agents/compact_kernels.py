"""The compact encoding's kernel (numba): which landmarks of a particle set changed
against the base its receivers hold, and which of the base's they no longer hold, in
one pass over the slots. numpy's version (``agents.compact.delta_flags``) converts and
gathers both whole sets first; it stays the reference that tests compare this with.
Import through ``agents.kernels.compact``: this module imports numba. Its kernels call
nothing of another file (as ``agents.filter_kernels`` says why).

The arithmetic is numpy's, dtype for dtype: wire values are float32, and the
thresholds are float32 too, as numpy makes a Python float that meets a float32 array.
"""

from __future__ import annotations

import numpy as np

from protocol.jit import njit

# The values of agents.compact, as float32 (numpy compares float32 arrays with them so).
CHANGE_M = np.float32(1e-3)
CHANGE_COV = np.float32(1e-3)
SCALE_FLOOR = np.float32(1e-12)
WIDEN = np.float32(1 + 1e-5)
COUNT_CAP = 255


@njit(cache=True)
def _wire_cov(sxx: float, sxy: float, syy: float) -> tuple[np.float32, np.float32,
                                                            np.float32]:
    """A covariance's three entries as float32, widened if rounding left it not
    positive definite (``agents.compact._wire``)."""
    c0, c1, c2 = np.float32(sxx), np.float32(sxy), np.float32(syy)
    d1 = np.float64(c1)
    if np.float64(c0) * np.float64(c2) - d1 * d1 <= 0:
        c0 = np.float32(c0 * WIDEN)
        c2 = np.float32(c2 * WIDEN)
    return c0, c1, c2


@njit(cache=True)
def _wire_count(c: int) -> int:
    return min(max(c, 0), COUNT_CAP)


@njit(cache=True)
def delta_flags(means: np.ndarray, covs: np.ndarray, counts: np.ndarray, labels: np.ndarray,
                b_means: np.ndarray, b_covs: np.ndarray, b_counts: np.ndarray,
                b_labels: np.ndarray, ancestry: np.ndarray, align: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """``agents.compact.delta_flags``: (changed (N, C), removed (N, C_b)).

    means : (N, C, 2);  covs : (N, C, 2, 2);  counts, labels : (N, C);  b_means,
    b_covs, b_counts the base's, (N_b, C_b, ...);  b_labels : (N, C_b), the labels of
    each particle's base row ancestry[i];  align : (N, C), the base slot of each slot's
    label (-1: none)
    """
    n, c = labels.shape
    cb = b_labels.shape[1]
    changed = np.zeros((n, c), dtype=np.bool_)
    removed = np.zeros((n, cb), dtype=np.bool_)
    kept = np.zeros(cb, dtype=np.bool_)
    for i in range(n):
        row = ancestry[i]
        kept[:] = False
        for s in range(c):
            if labels[i, s] < 0:
                continue
            k = align[i, s]
            if k < 0:
                changed[i, s] = True
                continue
            kept[k] = True
            b0, b1, b2 = _wire_cov(b_covs[row, k, 0, 0], b_covs[row, k, 0, 1],
                                   b_covs[row, k, 1, 1])
            c0, c1, c2 = _wire_cov(covs[i, s, 0, 0], covs[i, s, 0, 1], covs[i, s, 1, 1])
            limit = np.float32(CHANGE_COV * max(np.float32(abs(b0) + abs(b2)), SCALE_FLOOR))
            changed[i, s] = (
                abs(np.float32(means[i, s, 0]) - np.float32(b_means[row, k, 0])) > CHANGE_M
                or abs(np.float32(means[i, s, 1]) - np.float32(b_means[row, k, 1]))
                > CHANGE_M
                or abs(c0 - b0) > limit or abs(c1 - b1) > limit or abs(c2 - b2) > limit
                or _wire_count(counts[i, s]) != _wire_count(b_counts[row, k]))
        for k in range(cb):
            removed[i, k] = b_labels[i, k] >= 0 and not kept[k]
    return changed, removed
