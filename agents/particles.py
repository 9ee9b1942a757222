"""The particle set of one robot as arrays, never one Python object per particle.

Each particle holds a pose and a map of landmark slots. Occupied slots of a particle are
always a prefix ``[0, n_used[i])``: insertion fills the next free slots, deletion is
followed by compaction. Slot indices carry no meaning across particles or robots; a
landmark's identity is its *label* (an int64, -1 for an empty slot): the true id in
known-association mode, else a label minted from the observation that created it, so
that particles which created a landmark from the same observation agree on its label.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents import kernels
from agents.linalg import logsumexp
from agents.se2 import compose, transform_covs, transform_points

EMPTY = -1
COUNT_MAX = 1000


def width_of(labels: np.ndarray) -> int:
    """One past the last column of ``labels`` (N, C) with an occupied slot (numpy: the
    reference of the kernel)."""
    used = labels >= 0
    return int(used.any(axis=0).nonzero()[0].max() + 1) if used.any() else 0


def mint_labels(robot: int, t: int, index: np.ndarray) -> np.ndarray:
    """Labels for landmarks created at timestep ``t`` by robot ``robot`` from the
    observations ``index``: distinct from known-association ids (< 2**32) and unique
    across robots, timesteps and observations.

    index : array, shape (K,)  ->  array of int64, shape (K,)
    """
    return (np.int64(robot) << 40) | (np.int64(t) << 16) | np.asarray(index, dtype=np.int64)


@dataclass(slots=True, eq=False)
class ParticleSet:
    """N weighted particles with up to C landmark slots each.

    log_w : shape (N,), log weights (normalised so that logsumexp(log_w) = 0)
    poses : shape (N, 3)
    means : shape (N, C, 2);  covs : shape (N, C, 2, 2)
    labels : shape (N, C), int64, EMPTY where unused
    counts : shape (N, C), int16, existence evidence (observed minus missed)
    origin : shape (N,), each particle's row at the last ``mark()`` (resampling moves
        rows; the compact encoding sends deltas against a marked state)
    """

    log_w: np.ndarray
    poses: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    labels: np.ndarray
    counts: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))

    def __post_init__(self) -> None:
        if self.origin.shape[0] != self.log_w.shape[0]:
            self.mark()

    def mark(self) -> None:
        """Remember the current rows: ``origin`` becomes the identity."""
        self.origin = np.arange(self.log_w.shape[0])

    @classmethod
    def empty(cls, n: int, capacity: int = 32) -> ParticleSet:
        """N particles at the origin of their frame, equally weighted, with no landmarks."""
        return cls(
            log_w=np.full(n, -np.log(n)),
            poses=np.zeros((n, 3)),
            means=np.zeros((n, capacity, 2)),
            covs=np.tile(np.eye(2), (n, capacity, 1, 1)),
            labels=np.full((n, capacity), EMPTY, dtype=np.int64),
            counts=np.zeros((n, capacity), dtype=np.int16),
        )

    @property
    def n(self) -> int:
        return self.log_w.shape[0]

    @property
    def capacity(self) -> int:
        return self.labels.shape[1]

    @property
    def n_used(self) -> np.ndarray:
        """Occupied slots per particle, shape (N,)."""
        return (self.labels >= 0).sum(axis=1)

    @property
    def width(self) -> int:
        """Columns that hold any landmark: every slot at or beyond it is empty (through
        ``agents.fusion_kernels.width`` where numba is installed: asked for several
        times per consensus iteration, it costs numpy five operations)."""
        if kernels.AVAILABLE:
            return int(kernels.fusion().width(self.labels))
        return width_of(self.labels)

    def weights(self) -> np.ndarray:
        """Normalised linear weights, shape (N,)."""
        return np.exp(self.log_w - logsumexp(self.log_w))

    def normalise(self) -> None:
        self.log_w = self.log_w - logsumexp(self.log_w)

    def best(self) -> int:
        """Index of the highest-weight particle (the lowest index among ties)."""
        return int(np.argmax(self.log_w))

    def copy(self) -> ParticleSet:
        return ParticleSet(self.log_w.copy(), self.poses.copy(), self.means.copy(),
                           self.covs.copy(), self.labels.copy(), self.counts.copy(),
                           self.origin.copy())

    def select(self, idx: np.ndarray) -> None:
        """Replace the particles by copies of particles ``idx`` (resampling), equally weighted.

        idx : array of int, shape (N,)
        """
        # np.take copies rows of 2-D and wider arrays 10-25% faster than indexing does.
        self.poses = np.take(self.poses, idx, axis=0)
        self.means = np.take(self.means, idx, axis=0)
        self.covs = np.take(self.covs, idx, axis=0)
        self.labels = np.take(self.labels, idx, axis=0)
        self.counts = np.take(self.counts, idx, axis=0)
        self.origin = self.origin[idx]
        self.log_w = np.full(idx.shape[0], -np.log(idx.shape[0]))

    def reserve(self, need: int) -> None:
        """Grow the slot capacity to at least ``need`` (doubling, so growth is rare)."""
        if need <= self.capacity:
            return
        cap = max(need, 2 * self.capacity)
        extra = cap - self.capacity
        n = self.n
        self.means = np.concatenate([self.means, np.zeros((n, extra, 2))], axis=1)
        self.covs = np.concatenate([self.covs, np.tile(np.eye(2), (n, extra, 1, 1))], axis=1)
        self.labels = np.concatenate(
            [self.labels, np.full((n, extra), EMPTY, dtype=np.int64)], axis=1)
        self.counts = np.concatenate([self.counts, np.zeros((n, extra), np.int16)], axis=1)

    def insert(self, rows: np.ndarray, means: np.ndarray, covs: np.ndarray,
               labels: np.ndarray, counts: np.ndarray | int = 1) -> None:
        """Append landmark j to particle ``rows[j]``, at that particle's next free slot.

        rows : shape (K,);  means : shape (K, 2);  covs : shape (K, 2, 2);
        labels : shape (K,);  counts : shape (K,) or a scalar
        """
        if rows.size == 0:
            return
        n_used = self.n_used
        # Rank of each new landmark among those going to the same particle.
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        first = np.searchsorted(sorted_rows, sorted_rows, side="left")
        rank = np.empty_like(rows)
        rank[order] = np.arange(rows.size) - first
        cols = n_used[rows] + rank
        self.reserve(int(cols.max()) + 1)
        self.means[rows, cols] = means
        self.covs[rows, cols] = covs
        self.labels[rows, cols] = labels
        self.counts[rows, cols] = counts

    def delete(self, mask: np.ndarray) -> None:
        """Empty the slots where ``mask`` is true and compact every particle's slots.

        mask : bool, shape (N, C)
        """
        if not mask.any():
            return
        self.labels[mask] = EMPTY
        order = np.argsort(self.labels < 0, axis=1, kind="stable")
        # Each particle's slots in that order: np.take of rows of the flattened (N C)
        # slots, some 20 times faster than np.take_along_axis for the covariances.
        n, c = self.labels.shape
        flat = (np.arange(n)[:, None] * c + order).ravel()
        for name in ("means", "covs", "labels", "counts"):
            a = getattr(self, name)
            setattr(self, name, np.take(a.reshape(n * c, *a.shape[2:]), flat, axis=0)
                    .reshape(a.shape))

    def transform(self, T: np.ndarray) -> None:
        """Re-express the whole set in a new frame: T is the current frame in the new one.

        T : shape (3,)
        """
        self.poses = compose(T, self.poses)
        self.means = transform_points(T, self.means)
        self.covs = transform_covs(T, self.covs)


def find_slots(labels: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Slot of each queried label in each particle, or -1 where the particle lacks it.

    labels : shape (N, C);  query : shape (Z,)  ->  shape (N, Z)
    """
    if query.size == 0 or labels.shape[1] == 0:
        return np.full((labels.shape[0], query.size), -1)
    eq = labels[:, :, None] == query[None, None, :]
    slot = eq.argmax(axis=1)
    return np.where(eq.any(axis=1), slot, -1)
