"""Radio links between robots: signal strength, link drops and communication types."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from world.scenario import DropSpec

NO_LINK, MUTUAL, ONE_WAY, RADIO_ONLY = 0, 1, 2, 3
DROP, RESTORE = "drop", "restore"
_TIME_EPS = 1e-9  # s: a timed drop ends at the timestep whose time reaches its end

Cut = tuple[int, ...]  # a dropped link (a, b), a < b, or (a,): every link of robot a


def link_key(robots: Iterable[int]) -> Cut:
    """The key of a drop of the link between ``robots`` (one id: all of its links)."""
    return tuple(sorted(int(r) for r in robots))


def drop_changes(before: frozenset[Cut], after: frozenset[Cut]) -> list[tuple[str, Cut]]:
    """The drops that ended (``restore``) and began (``drop``) from one set of cuts in
    force to the next, in that order and sorted."""
    return ([(RESTORE, c) for c in sorted(before - after)]
            + [(DROP, c) for c in sorted(after - before)])


def link_strengths(poses: ArrayLike, radio_range: float) -> np.ndarray:
    """Signal strength ``max(0, 1 - d / range)`` between every two robots, 0 on the
    diagonal.

    poses : shape (K, 3) or (K, 2) -> shape (K, K), values in [0, 1]
    """
    xy = np.asarray(poses, dtype=float)[:, :2]
    d = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    strength = np.maximum(0.0, 1.0 - d / radio_range)
    np.fill_diagonal(strength, 0.0)
    return strength


def cut_mask(ids: Sequence[int], cuts: Iterable[Cut]) -> np.ndarray:
    """The links that ``cuts`` remove: a pair ``(a, b)`` cuts one link, a single
    ``(a,)`` every link of robot a.

    ids : the K robot ids, in matrix order -> shape (K, K) bool, symmetric
    """
    index = {robot: i for i, robot in enumerate(ids)}
    cut = np.zeros((len(index), len(index)), dtype=bool)
    for link in cuts:
        if len(link) == 1:
            cut[index[link[0]], :] = cut[:, index[link[0]]] = True
        else:
            a, b = index[link[0]], index[link[1]]
            cut[a, b] = cut[b, a] = True
    return cut


def comm_types(links: ArrayLike, detects: ArrayLike) -> np.ndarray:
    """The communication type of every pair (paper section 2.D).

    0: no radio link; 1: linked and each detects the other; 2: linked, one detects the
    other; 3: linked, no detection.
    links : shape (K, K) strengths; detects : shape (K, K) bool, ``[a, b]`` when a
    detects b -> shape (K, K) int8, symmetric
    """
    linked = np.asarray(links) > 0
    det = np.asarray(detects, dtype=bool)
    seen = det.astype(np.int8) + det.T.astype(np.int8)  # 2 mutual, 1 one-way, 0 none
    kinds = np.choose(seen, [RADIO_ONLY, ONE_WAY, MUTUAL]).astype(np.int8)
    return np.where(linked, kinds, NO_LINK).astype(np.int8)


class LinkDrops:
    """The link drops of a world: scheduled ones (``[[drops]]``) and live ones, which
    last until restored or for a given time from the timestep they first apply at."""

    def __init__(self, robot_ids: Sequence[int], scheduled: Sequence[DropSpec],
                 scenario: str) -> None:
        self.robot_ids = list(robot_ids)
        self._scheduled = list(scheduled)
        self._scenario = scenario
        self._live: dict[Cut, float] = {}  # live drop -> its end (inf: until restored)
        self._starting: dict[Cut, float] = {}  # timed drop -> duration, not applied yet

    def require(self, robot: int) -> None:
        """Raise ``ValueError`` unless ``robot`` is one of the world's robots."""
        if robot not in self.robot_ids:
            known = ", ".join(map(str, self.robot_ids))
            raise ValueError(f"no robot {robot} in scenario {self._scenario!r} "
                             f"(robots: {known})")

    def set(self, a: int, b: int | None, active: bool, duration: float | None = None
            ) -> bool:
        """Cut (``active``) or restore a live link drop: the link a-b, or with ``b``
        None every link of a. A cut lasts ``duration`` seconds from the next timestep
        (None: until restored) and replaces a live drop of the same link. Scheduled
        drops apply regardless. Return False for a restore with no live drop to end."""
        self.require(a)
        if b is not None:
            self.require(b)
            if a == b:
                raise ValueError(f"a link joins two robots, got {a} and {b}")
        key = link_key((a,) if b is None else (a, b))
        found = self._live.pop(key, None) is not None
        found = self._starting.pop(key, None) is not None or found
        if active:
            if duration is None:
                self._live[key] = math.inf
            else:
                self._starting[key] = duration
        return active or found

    def cut_at(self, time: float) -> frozenset[Cut]:
        """The drops in force at ``time`` (seconds), scheduled and live. Call it once
        per timestep, in time order: it starts the clock of the timed drops set since
        and ends those whose time is up."""
        for key, duration in self._starting.items():
            self._live[key] = time + duration
        self._starting.clear()
        for key in [k for k, end in self._live.items() if end <= time + _TIME_EPS]:
            del self._live[key]
        scheduled = {link_key(d.link) for d in self._scheduled if d.start <= time < d.end}
        return frozenset(scheduled | self._live.keys())

    def apply(self, time: float, strength: np.ndarray) -> tuple[np.ndarray, frozenset[Cut]]:
        """The signal strengths of timestep ``time`` with the links cut then at 0, and
        the cuts (see ``cut_at``, which this calls).

        strength : shape (K, K), in ``robot_ids`` order -> shape (K, K), the cuts"""
        cut = self.cut_at(time)
        return np.where(cut_mask(self.robot_ids, cut), 0.0, strength), cut
