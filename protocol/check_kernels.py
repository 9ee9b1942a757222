"""The check of a consensus state's landmark arrays (numba), in one pass over the slots:
at a few thousand slots numpy spends most of its time between its dozen operations.
It names the problem the numpy check names, whichever slots hold which problems.
``protocol.messages`` keeps the numpy check as the reference that tests compare this
with, and uses it where numba is missing. This module imports numba.
"""

from __future__ import annotations

import numpy as np

from protocol.jit import njit

OK, MEANS_NOT_FINITE, COVS_NOT_FINITE, NOT_SYMMETRIC, NOT_POSITIVE, BAD_LABEL = range(6)


@njit(cache=True)
def landmarks_problem(means: np.ndarray, covs: np.ndarray, labels: np.ndarray) -> int:
    """The problem the numpy reference names (``OK`` if none), in one pass: of those
    found, the first in its order — a mean entry not finite (any slot), a covariance
    entry not finite (any slot), a label below -1, a used slot's covariance not
    symmetric, one not positive definite.

    means : (N, M, 2);  covs : (N, M, 2, 2);  labels : (N, M)
    """
    n, m = labels.shape
    covs_bad = label_bad = asym = not_pd = False
    for i in range(n):
        for s in range(m):
            if not (np.isfinite(means[i, s, 0]) and np.isfinite(means[i, s, 1])):
                return MEANS_NOT_FINITE  # first in the order: nothing else matters
            sxx, sxy = covs[i, s, 0, 0], covs[i, s, 0, 1]
            syx, syy = covs[i, s, 1, 0], covs[i, s, 1, 1]
            if not (np.isfinite(sxx) and np.isfinite(sxy) and np.isfinite(syx)
                    and np.isfinite(syy)):
                covs_bad = True
                continue
            lab = labels[i, s]
            if lab < -1:
                label_bad = True
            if lab < 0:
                continue
            if abs(sxy - syx) > 1e-9 * (abs(sxx) + abs(syy)):
                asym = True
            elif not (sxx > 0 and syy > 0 and sxx * syy - sxy * sxy > 0):
                not_pd = True
    if covs_bad:
        return COVS_NOT_FINITE
    if label_bad:
        return BAD_LABEL
    if asym:
        return NOT_SYMMETRIC
    if not_pd:
        return NOT_POSITIVE
    return OK
