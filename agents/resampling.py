"""Resampling of weighted particles: systematic and stratified, and the effective
sample size that decides when to resample."""

from __future__ import annotations

import numpy as np


def effective_sample_size(weights: np.ndarray) -> float:
    """1 / sum(w^2) of normalised weights.

    weights : shape (N,), summing to 1
    """
    return float(1.0 / np.sum(weights * weights))


def systematic(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn with one uniform offset and N evenly spaced pointers.

    weights : shape (N,), summing to 1  ->  int array, shape (N,)
    """
    n = weights.shape[0]
    pointers = (rng.random() + np.arange(n)) / n
    return _draw(weights, pointers)


def stratified(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices drawn with one independent uniform in each of N equal strata.

    weights : shape (N,), summing to 1  ->  int array, shape (N,)
    """
    n = weights.shape[0]
    pointers = (rng.random(n) + np.arange(n)) / n
    return _draw(weights, pointers)


def _draw(weights: np.ndarray, pointers: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0  # guard against rounding leaving the last pointer past the end
    return np.searchsorted(cdf, pointers, side="right").clip(0, weights.shape[0] - 1)


RESAMPLERS = {"systematic": systematic, "stratified": stratified}
