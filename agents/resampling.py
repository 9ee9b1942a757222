"""Resampling of weighted particles: systematic and stratified, and the effective
sample size that decides when to resample."""

from __future__ import annotations

import numpy as np


def effective_sample_size(weights: np.ndarray) -> float:
    """1 / sum(w^2) of normalised weights.

    weights : shape (N,), summing to 1
    """
    return float(1.0 / np.sum(weights * weights))


def uniforms(resampler: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """The uniform draws that place N pointers: one offset that all share (systematic)
    or one in each of N equal strata (stratified).

    ->  shape (1,) or (N,)
    """
    return rng.random(1 if resampler == "systematic" else n)


def resample(resampler: str, weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn by ``resampler`` ("systematic" or "stratified"): pointer i at
    (u_i + i) / N with the ``uniforms`` u (numpy: the reference of the kernel).

    weights : shape (N,), summing to 1  ->  int array, shape (N,)
    """
    n = weights.shape[0]
    pointers = (uniforms(resampler, n, rng) + np.arange(n)) / n
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0  # guard against rounding leaving the last pointer past the end
    return np.searchsorted(cdf, pointers, side="right").clip(0, n - 1)
