"""The compact encoding of a particle set (``ConsensusCompact``): float32 landmarks with
the three unique covariance entries, labels through a table, and deltas against a base
the receivers hold, by label, so that only landmarks that changed are sent.

``encode`` and ``decode`` are exact inverses on what is sent: a sender keeps, as the
base of its next deltas, the state its receivers rebuild (``decode`` of its own
message), never its float64 state, so no drift accumulates between the two.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from agents import kernels
from agents.consensus import align_labels
from agents.particles import EMPTY, ParticleSet
from protocol import ConsensusCompact, ConsensusMsg, ProtocolError
from protocol.messages import unchecked

COUNT_CAP = 255  # existence counts travel as one byte; beyond this they mean "confirmed"
# A landmark counts as changed when its mean moved more than this (m), or a covariance
# entry more than this fraction of the covariance's scale.
CHANGE_M = 1e-3
CHANGE_COV = 1e-3


@dataclass(frozen=True, slots=True)
class Landmarks:
    """The landmark fields of a compact message (see ``ConsensusCompact``)."""

    ancestry: np.ndarray
    label_table: np.ndarray
    ent_rows: np.ndarray
    ent_label: np.ndarray
    ent_means: np.ndarray
    ent_covs: np.ndarray
    ent_counts: np.ndarray
    rem_rows: np.ndarray
    rem_label: np.ndarray


def _wire(means: np.ndarray, covs: np.ndarray, counts: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Landmarks as they travel: means (..., 2) and covariances (..., 3) as float32,
    counts (...) as bytes. A covariance that float32 rounding would leave not positive
    definite is widened.   means : (..., 2);  covs : (..., 2, 2);  counts : (...)"""
    wire = np.stack([covs[..., 0, 0], covs[..., 0, 1], covs[..., 1, 1]],
                    axis=-1).astype(np.float32)
    det = wire[..., 0].astype(np.float64) * wire[..., 2] - wire[..., 1].astype(np.float64) ** 2
    bad = det <= 0
    if bad.any():
        wire[bad, 0] *= np.float32(1 + 1e-5)
        wire[bad, 2] *= np.float32(1 + 1e-5)
    return means.astype(np.float32), wire, np.clip(counts, 0, COUNT_CAP).astype(np.uint8)


def _index_dtype(size: int) -> type:
    return np.int16 if size < np.iinfo(np.int16).max else np.int32


def delta_flags(ps: ParticleSet, base: ParticleSet, ancestry: np.ndarray,
                base_labels: np.ndarray, align: np.ndarray, compiled: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """Which of our landmarks a delta against ``base`` carries (new, or moved as it
    travels: a mean by more than ``CHANGE_M``, a covariance entry by more than
    ``CHANGE_COV`` of its scale, another count) and which of the base's it removes (its
    rows hold them, our particles do not). ``compiled``: in one pass through
    ``agents.compact_kernels`` (same result).

    ancestry : (N,), each particle's base row;  base_labels : (N, C_b), the labels of
    those rows;  align : (N, C), our slot -> the base row's slot with its label (-1:
    none)  ->  changed (N, C), removed (N, C_b)
    """
    if compiled:
        return kernels.compact().delta_flags(ps.means, ps.covs, ps.counts, ps.labels,
                                             base.means, base.covs, base.counts,
                                             base_labels, ancestry, align)
    occupied = ps.labels >= 0
    means, covs, counts = _wire(ps.means, ps.covs, ps.counts)
    # Base row ancestry[i]'s slot slot[i, s], by flat index: np.take gathers rows of a
    # 2-D array several times faster than indexing by two index arrays.
    flat = ancestry[:, None] * base.capacity + np.maximum(align, 0)
    b_means, b_covs, b_counts = (np.take(v.reshape(-1, *v.shape[2:]), flat, axis=0)
                                 for v in _wire(base.means, base.covs, base.counts))
    limit = CHANGE_COV * np.maximum(np.abs(b_covs[..., 0]) + np.abs(b_covs[..., 2]), 1e-12)
    dm, dc = np.abs(means - b_means), np.abs(covs - b_covs)
    # Entry by entry: numpy reduces a last axis of two or three slowly.
    moved = ((dm[..., 0] > CHANGE_M) | (dm[..., 1] > CHANGE_M) | (dc[..., 0] > limit)
             | (dc[..., 1] > limit) | (dc[..., 2] > limit) | (counts != b_counts))
    kept = np.zeros((ps.n, base.capacity), dtype=bool)
    r, c = np.nonzero(occupied & (align >= 0))
    kept[r, align[r, c]] = True
    return occupied & ((align < 0) | moved), (base_labels >= 0) & ~kept


def encode(ps: ParticleSet, base: ParticleSet | None, compiled: bool = False) -> Landmarks:
    """The landmarks of ``ps`` against ``base`` (None: a full set). ``ps.origin`` gives
    each particle's row in the base. ``compiled``: labels aligned and the delta found by
    the compiled kernels.

    ps : N particles, C slots;  base : N_b particles (the receivers' rebuilt state)
    """
    n = ps.n
    if base is None:
        changed = ps.labels >= 0
        removed = np.zeros((n, 0), dtype=bool)
        base_labels = np.zeros((n, 0), dtype=np.int64)
        ancestry = np.arange(n, dtype=np.int32)
    else:
        ancestry = ps.origin.astype(np.int32)
        base_labels = base.labels[ancestry]
        align = align_labels(ps.labels, base_labels, compiled)  # our slot -> base row's
        changed, removed = delta_flags(ps, base, ancestry, base_labels, align, compiled)
    e_p, e_c = np.nonzero(changed)
    r_p, r_c = np.nonzero(removed)
    labels = np.concatenate([ps.labels[e_p, e_c], base_labels[r_p, r_c]])
    table, index = np.unique(labels, return_inverse=True)
    idx = index.astype(_index_dtype(table.size))
    means, covs, counts = _wire(ps.means[e_p, e_c], ps.covs[e_p, e_c], ps.counts[e_p, e_c])
    return Landmarks(
        ancestry=ancestry, label_table=table.astype(np.int64),
        ent_rows=np.bincount(e_p, minlength=n).astype(np.int32), ent_label=idx[:e_p.size],
        ent_means=means, ent_covs=covs, ent_counts=counts,
        rem_rows=np.bincount(r_p, minlength=n).astype(np.int32), rem_label=idx[e_p.size:])


def _slots_of(ps: ParticleSet, rows: np.ndarray, labels: np.ndarray,
              compiled: bool) -> np.ndarray:
    """The slot holding ``labels[j]`` in particle ``rows[j]`` (-1: none); ``rows``
    ascending. rows, labels : shape (K,)  ->  shape (K,)"""
    if rows.size == 0 or ps.capacity == 0:
        return np.full(rows.size, -1, dtype=np.intp)
    if rows.size <= 4 * ps.n:  # few: compare each with its particle's labels directly
        eq = ps.labels[rows] == labels[:, None]
        return np.where(eq.any(axis=1), eq.argmax(axis=1), -1)
    counts = np.bincount(rows, minlength=ps.n)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    col = np.arange(rows.size) - first[rows]
    padded = np.full((ps.n, int(counts.max())), EMPTY, dtype=np.int64)
    padded[rows, col] = labels
    return align_labels(padded, ps.labels, compiled)[rows, col]


def decode(log_w: np.ndarray, poses: np.ndarray, lm: Landmarks,
           base: ParticleSet | None, compiled: bool = False) -> ParticleSet:
    """The particle set a compact message describes, rebuilt on ``base`` (None for a
    full set). Raises ValueError if the message needs a base row the base lacks."""
    n = log_w.shape[0]
    if base is None:
        ps = ParticleSet.empty(n, capacity=0)
    else:
        if lm.ancestry.size and (lm.ancestry.min() < 0 or lm.ancestry.max() >= base.n):
            raise ValueError("ancestry points outside the base")
        a = lm.ancestry
        ps = ParticleSet(log_w.copy(), poses.copy(), base.means[a], base.covs[a],
                         base.labels[a], base.counts[a])
    ps.log_w, ps.poses = np.array(log_w, dtype=float), np.array(poses, dtype=float)
    table = lm.label_table
    r_rows = np.repeat(np.arange(n), lm.rem_rows)
    gone = _slots_of(ps, r_rows, table[lm.rem_label.astype(np.intp)], compiled)
    mask = np.zeros(ps.labels.shape, dtype=bool)
    mask[r_rows[gone >= 0], gone[gone >= 0]] = True
    ps.delete(mask)
    e_rows = np.repeat(np.arange(n), lm.ent_rows)
    labels = table[lm.ent_label.astype(np.intp)]
    means = lm.ent_means.astype(np.float64)
    covs = lm.ent_covs.astype(np.float64)[:, [0, 1, 1, 2]].reshape(-1, 2, 2)  # sxx sxy syy
    counts = lm.ent_counts.astype(np.int16)
    slot = _slots_of(ps, e_rows, labels, compiled)
    hit = slot >= 0
    ps.means[e_rows[hit], slot[hit]] = means[hit]
    ps.covs[e_rows[hit], slot[hit]] = covs[hit]
    ps.counts[e_rows[hit], slot[hit]] = counts[hit]
    ps.insert(e_rows[~hit], means[~hit], covs[~hit], labels[~hit], counts[~hit])
    return ps


def landmarks_of(msg: ConsensusCompact) -> Landmarks:
    """The landmark fields of a received message."""
    return Landmarks(msg.ancestry, msg.label_table, msg.ent_rows, msg.ent_label,
                     msg.ent_means, msg.ent_covs, msg.ent_counts, msg.rem_rows, msg.rem_label)


Key = tuple[int, int]  # (timestep, iteration) of a message


class CompactCodec:
    """One agent's side of the compact encoding: the states it sent (as its receivers
    rebuild them), the states it rebuilt of each neighbour's, and which of its own each
    neighbour holds (from the acknowledgements in their messages)."""

    KEEP = 4  # states kept per sender: bases are never older than a few iterations

    def __init__(self, robot: int, compiled: bool = False) -> None:
        self.robot = robot
        self.compiled = compiled  # align labels through the compiled kernel
        self._sent: OrderedDict[Key, ParticleSet] = OrderedDict()
        self._held: dict[int, OrderedDict[Key, ParticleSet]] = {}
        self._acked: dict[int, set[Key]] = {}

    def _keep(self, store: OrderedDict[Key, ParticleSet], key: Key, ps: ParticleSet) -> None:
        store[key] = ps
        while len(store) > self.KEEP:
            store.popitem(last=False)

    def outgoing(self, base: ConsensusMsg, ps: ParticleSet, receivers: list[int]
                 ) -> ConsensusCompact:
        """The compact form of ``base`` (a full message of ``ps``'s state): a delta
        against the newest sent state every receiver holds, else a full set. Marks
        ``ps`` so that the next delta knows where its particles came from."""
        common = set(self._sent)
        for j in receivers:
            common &= self._acked.get(j, set())
        key = max(common) if common else None
        prior = self._sent[key] if key is not None else None
        lm = encode(ps, prior, self.compiled)
        acks = [(j, t, it) for j, store in sorted(self._held.items()) for t, it in store]
        a = np.array(acks, dtype=np.int32).reshape(-1, 3)
        msg = unchecked(  # its receivers validate it
            ConsensusCompact, run=base.run, sender=base.sender, t=base.t, iteration=base.iteration,
            frame=base.frame, degree=base.degree, change=base.change,
            base_t=key[0] if key else -1, base_iteration=key[1] if key else -1,
            log_w=base.log_w, poses=base.poses, **_fields(lm), det_ids=base.det_ids,
            det=base.det, det_has_heading=base.det_has_heading, frame_from=base.frame_from,
            frame_to=base.frame_to, frame_T=base.frame_T,
            acks_from=a[:, 0].copy(), acks_t=a[:, 1].copy(), acks_it=a[:, 2].copy())
        self._keep(self._sent, (base.t, base.iteration),
                   decode(base.log_w, base.poses, lm, prior, self.compiled))
        ps.mark()
        return msg

    def forget(self, peer: int) -> None:
        """Drop what is known of ``peer``'s states and of what it holds (it restarted)."""
        self._held.pop(peer, None)
        self._acked.pop(peer, None)

    def incoming(self, msg: ConsensusCompact) -> ConsensusMsg:
        """The full state a compact message describes. Raises ProtocolError when its
        base is not held."""
        mine = msg.acks_from == self.robot
        self._acked[msg.sender] = set(zip(msg.acks_t[mine].tolist(), msg.acks_it[mine].tolist(),
                                          strict=True))
        store = self._held.setdefault(msg.sender, OrderedDict())
        prior = None
        if msg.base_t >= 0:
            prior = store.get((msg.base_t, msg.base_iteration))
            if prior is None:
                raise ProtocolError(f"delta on ({msg.base_t}, {msg.base_iteration}), a state "
                                    "not held")
        try:
            ps = decode(msg.log_w, msg.poses, landmarks_of(msg), prior, self.compiled)
        except ValueError as err:
            raise ProtocolError(f"bad delta: {err}") from None
        self._keep(store, (msg.t, msg.iteration), ps)
        w = ps.width
        # Every field has its spec's dtype and shape by construction from a decoded
        # message and a held state; what the rebuild may still get wrong is the state
        # itself (a float32 covariance no longer positive definite, say): ``check``.
        full = unchecked(
            ConsensusMsg, run=msg.run, sender=msg.sender, t=msg.t, iteration=msg.iteration,
            frame=msg.frame, degree=msg.degree, change=msg.change, log_w=ps.log_w, poses=ps.poses,
            means=ps.means[:, :w], covs=ps.covs[:, :w], labels=ps.labels[:, :w],
            counts=ps.counts[:, :w], det_ids=msg.det_ids, det=msg.det,
            det_has_heading=msg.det_has_heading, frame_from=msg.frame_from,
            frame_to=msg.frame_to, frame_T=msg.frame_T)
        full.check({"N": ps.n})
        return full


def _fields(lm: Landmarks) -> dict[str, np.ndarray]:
    return {name: getattr(lm, name) for name in Landmarks.__slots__}
