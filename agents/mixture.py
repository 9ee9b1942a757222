"""Covariances of the particle mixture about the reported estimate, for the report.

A report carries the best particle's pose and map. How uncertain they are is what the
whole particle set says: the truth is distributed as the weighted mixture of the
particles (a point mass per pose; a Gaussian per landmark, among the particles that
hold its label). The covariance of the error of an estimate ``e`` under that mixture
is its weighted second moment about ``e``: the mixture's covariance plus the outer
product of ``e``'s offset from the mixture mean. That is the covariance NEES needs for
the reported estimate.

Pure numpy, vectorised over particles and landmarks.
"""

from __future__ import annotations

import numpy as np

from agents.se2 import wrap_angle


def pose_mixture_cov(poses: np.ndarray, weights: np.ndarray, about: np.ndarray) -> np.ndarray:
    """Weighted second moment of the particles' poses about ``about`` (heading
    differences wrapped).

    poses : shape (N, 3);  weights : shape (N,), summing to 1;  about : shape (3,)
    ->  shape (3, 3), symmetric
    """
    d = poses - about
    d[:, 2] = wrap_angle(d[:, 2])
    cov = (weights[:, None] * d).T @ d
    return 0.5 * (cov + cov.T)


def landmark_mixture_covs(means: np.ndarray, covs: np.ndarray, labels: np.ndarray,
                          weights: np.ndarray, query: np.ndarray,
                          about: np.ndarray) -> np.ndarray:
    """For each queried label, the mixture of the Gaussians of the particles' slots that
    hold it (their weights renormalised among them): its second moment about the
    matching row of ``about``, i.e. the weighted mean of their covariances plus the
    weighted spread of their means about it. A label may be queried more than once (a
    map may hold two estimates of one label, each with its own ``about``); a label no
    particle holds gets NaN.

    means : shape (N, C, 2);  covs : shape (N, C, 2, 2);  labels : shape (N, C), -1 for
    an empty slot;  weights : shape (N,);  query : shape (M,);  about : shape (M, 2)
    ->  shape (M, 3): the unique entries ``sxx, sxy, syy``
    """
    uniq, first, inv = np.unique(query, return_index=True, return_inverse=True)
    u = uniq.shape[0]
    flat = labels.ravel()
    at = np.minimum(np.searchsorted(uniq, flat), max(u - 1, 0))
    hit = (flat >= 0) & (uniq[at] == flat) if u else np.zeros(flat.size, bool)
    slot = np.flatnonzero(hit)  # into the (N * C) slots
    which = at[hit]  # the distinct label each held slot is
    w = weights[slot // labels.shape[1]]
    # Moments about the first query row of each label (a nearby point, for precision),
    # moved to each row's own point below.
    ref = about[first]
    d = means.reshape(-1, 2)[slot] - ref[which]
    c = covs.reshape(-1, 2, 2)[slot]
    parts = (w, w * d[:, 0], w * d[:, 1], w * (c[:, 0, 0] + d[:, 0] * d[:, 0]),
             w * (0.5 * (c[:, 0, 1] + c[:, 1, 0]) + d[:, 0] * d[:, 1]),
             w * (c[:, 1, 1] + d[:, 1] * d[:, 1]))
    sums = np.column_stack([np.bincount(which, weights=x, minlength=u) for x in parts])
    with np.errstate(invalid="ignore", divide="ignore"):
        mom = sums[:, 1:] / sums[:, :1]  # mean offset (2), second moment (3), per label
    mean, m2 = mom[inv, :2], mom[inv, 2:]
    s = about - ref[inv]
    return np.column_stack([m2[:, 0] - 2.0 * mean[:, 0] * s[:, 0] + s[:, 0] * s[:, 0],
                            m2[:, 1] - mean[:, 0] * s[:, 1] - mean[:, 1] * s[:, 0]
                            + s[:, 0] * s[:, 1],
                            m2[:, 2] - 2.0 * mean[:, 1] * s[:, 1] + s[:, 1] * s[:, 1]])
