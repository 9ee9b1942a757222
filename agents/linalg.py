"""Small numerical kernels used across the estimator, written for batches of 2x2
blocks and 1-D log weights (where library versions spend their time on checks)."""

from __future__ import annotations

import numpy as np


def logsumexp(a: np.ndarray) -> float:
    """log(sum(exp(a))) of a 1-D array, stable for large magnitudes.

    a : shape (N,)
    """
    m = a.max()
    if not np.isfinite(m):
        return float(m)
    return float(m + np.log(np.exp(a - m).sum()))


def inv2(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of 2x2 matrices.

    S : shape (..., 2, 2)  ->  (shape (..., 2, 2), shape (...))
    """
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    inv = np.empty_like(S)
    inv[..., 0, 0] = d
    inv[..., 0, 1] = -b
    inv[..., 1, 0] = -c
    inv[..., 1, 1] = a
    return inv / det[..., None, None], det


def mahalanobis2(nu: np.ndarray, S_inv: np.ndarray) -> np.ndarray:
    """nu^T S^-1 nu.   nu : shape (..., 2);  S_inv : shape (..., 2, 2)  ->  shape (...)"""
    return (nu[..., 0] * (S_inv[..., 0, 0] * nu[..., 0] + S_inv[..., 0, 1] * nu[..., 1])
            + nu[..., 1] * (S_inv[..., 1, 0] * nu[..., 0] + S_inv[..., 1, 1] * nu[..., 1]))
