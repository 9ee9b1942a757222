"""The check of a consensus state's landmark arrays (numba), in one pass over the slots:
at a few thousand slots numpy spends most of its time between its dozen operations.
``protocol.messages`` keeps the numpy check as the reference that tests compare this
with, and uses it where numba is missing. This module imports numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

OK, MEANS_NOT_FINITE, COVS_NOT_FINITE, NOT_SYMMETRIC, NOT_POSITIVE, BAD_LABEL = range(6)


@njit(cache=True)
def landmarks_problem(means: np.ndarray, covs: np.ndarray, labels: np.ndarray) -> int:
    """The first problem found (``OK`` if none): a mean or covariance entry not finite
    (any slot), a used slot's covariance not symmetric or not positive definite, a
    label below -1.

    means : (N, M, 2);  covs : (N, M, 2, 2);  labels : (N, M)
    """
    n, m = labels.shape
    for i in range(n):
        for s in range(m):
            if not (np.isfinite(means[i, s, 0]) and np.isfinite(means[i, s, 1])):
                return MEANS_NOT_FINITE
            sxx, sxy = covs[i, s, 0, 0], covs[i, s, 0, 1]
            syx, syy = covs[i, s, 1, 0], covs[i, s, 1, 1]
            if not (np.isfinite(sxx) and np.isfinite(sxy) and np.isfinite(syx)
                    and np.isfinite(syy)):
                return COVS_NOT_FINITE
            lab = labels[i, s]
            if lab < -1:
                return BAD_LABEL
            if lab < 0:
                continue
            if abs(sxy - syx) > 1e-9 * (abs(sxx) + abs(syy)):
                return NOT_SYMMETRIC
            if not (sxx > 0 and syy > 0 and sxx * syy - sxy * sxy > 0):
                return NOT_POSITIVE
    return OK
