"""Radio links between robots: signal strength, link drops and communication types."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from numpy.typing import ArrayLike

from world.scenario import DropSpec

NO_LINK, MUTUAL, ONE_WAY, RADIO_ONLY = 0, 1, 2, 3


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


def cut_mask(ids: Sequence[int], cuts: Iterable[tuple[int, ...]]) -> np.ndarray:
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
    """The link drops of a world: scheduled ones (``[[drops]]``) and live ones."""

    def __init__(self, robot_ids: Sequence[int], scheduled: Sequence[DropSpec],
                 scenario: str) -> None:
        self.robot_ids = list(robot_ids)
        self._scheduled = list(scheduled)
        self._scenario = scenario
        self._live_pairs: set[frozenset[int]] = set()
        self._live_isolated: set[int] = set()

    def require(self, robot: int) -> None:
        """Raise ``ValueError`` unless ``robot`` is one of the world's robots."""
        if robot not in self.robot_ids:
            known = ", ".join(map(str, self.robot_ids))
            raise ValueError(f"no robot {robot} in scenario {self._scenario!r} "
                             f"(robots: {known})")

    def set(self, a: int, b: int | None, active: bool) -> None:
        """Cut (``active``) or restore a live link drop: the link a-b, or with ``b``
        None every link of a. Scheduled drops apply regardless."""
        self.require(a)
        if b is None:
            (self._live_isolated.add if active else self._live_isolated.discard)(a)
            return
        self.require(b)
        if a == b:
            raise ValueError(f"a link joins two robots, got {a} and {b}")
        pair = frozenset((a, b))
        (self._live_pairs.add if active else self._live_pairs.discard)(pair)

    def cuts(self, time: float) -> np.ndarray:
        """Links cut at ``time`` (seconds), shape (K, K) bool, in ``robot_ids`` order."""
        scheduled = [d.link for d in self._scheduled if d.start <= time < d.end]
        live = [tuple(p) for p in self._live_pairs] + [(a,) for a in self._live_isolated]
        return cut_mask(self.robot_ids, scheduled + live)
