"""Filter consistency (DESIGN.md section 6): the normalised estimation error squared.

NEES = e^T P^-1 e, for an estimate's error e and the covariance P the filter claims for
it; for a consistent filter it is chi-square distributed with the state's dimension as
degrees of freedom, so its mean is that dimension and 95% of the values lie in the
two-sided 95% band. Pure numpy/scipy.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from cslam.metrics import wrap_angle

MIN_EIGEN_RATIO = 1e-12
"""A covariance whose smallest eigenvalue is below this fraction of its largest counts
as singular (a particle cloud collapsed onto fewer points than dimensions): its inverse
would be rounding error."""


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per estimate; NaN where P is singular (``MIN_EIGEN_RATIO``) or not
    positive definite, or anything is not finite.

    Parameters: ``err`` shape (..., d); ``cov`` shape (..., d, d). Returns shape (...).
    """
    err, cov = np.asarray(err, dtype=float), np.asarray(cov, dtype=float)
    d = err.shape[-1]
    ok = np.isfinite(err).all(axis=-1) & np.isfinite(cov).all(axis=(-2, -1))
    safe = np.where(ok[..., None, None], cov, np.eye(d))
    eig = np.linalg.eigvalsh(0.5 * (safe + np.swapaxes(safe, -1, -2)))  # ascending
    ok &= (eig[..., 0] > MIN_EIGEN_RATIO * eig[..., -1]) & (eig[..., -1] > 0)
    safe = np.where(ok[..., None, None], safe, np.eye(d))
    e = np.where(ok[..., None], err, 0.0)
    x = np.linalg.solve(safe, e[..., None])[..., 0]
    return np.where(ok, np.einsum("...i,...i->...", e, x), np.nan)


def band95(dof: int) -> tuple[float, float]:
    """The two-sided 95% band of a chi-square with ``dof`` degrees of freedom."""
    return float(chi2.ppf(0.025, dof)), float(chi2.ppf(0.975, dof))


def summarise(values: np.ndarray, dof: int) -> tuple[float, float]:
    """Mean of the finite NEES values and the fraction of them inside the 95% band of
    ``dof`` degrees of freedom (NaN, NaN when none is finite).

    Parameters: ``values`` shape (N,).
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return math.nan, math.nan
    lo, hi = band95(dof)
    return float(v.mean()), float(np.mean((v >= lo) & (v <= hi)))


def pose_nees(est: np.ndarray, truth: np.ndarray, start: np.ndarray,
              cov: np.ndarray) -> float:
    """NEES of a pose (x, y, heading; 3 degrees of freedom) whose covariance ``cov`` is
    in the local frame of origin ``start``: turned into the world by the start's
    heading, as the estimate was.

    Parameters: ``est``, ``truth`` shape (3,), world frame; ``start`` shape (3,);
    ``cov`` shape (3, 3).
    """
    c, s = math.cos(float(start[2])), math.sin(float(start[2]))
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    err = np.array([est[0] - truth[0], est[1] - truth[1], wrap_angle(est[2] - truth[2])])
    return float(nees(err, turn @ cov @ turn.T))


def unique_to_matrix(covs: np.ndarray) -> np.ndarray:
    """2x2 covariances from their unique entries ``sxx, sxy, syy``.

    Parameters: ``covs`` shape (..., 3). Returns shape (..., 2, 2).
    """
    covs = np.asarray(covs, dtype=float)
    return np.stack([np.stack([covs[..., 0], covs[..., 1]], axis=-1),
                     np.stack([covs[..., 1], covs[..., 2]], axis=-1)], axis=-2)
