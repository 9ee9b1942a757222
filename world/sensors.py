"""Range-bearing sensing (eq. 38) of landmarks and of other robots.

Ranges in metres, bearings in radians in [-pi, pi), measured from the robot's heading
(counter-clockwise positive). A sensor sees a point closer than ``max_range`` whose
bearing is within half its field of view either side of the heading.
"""

from __future__ import annotations

import itertools

import numpy as np
from numpy.typing import ArrayLike

from world.motion import wrap_angle


def polar(poses: ArrayLike, points: ArrayLike) -> np.ndarray:
    """Noise-free range and bearing (eq. 38) from every pose to every point.

    poses : shape (K, 3); points : shape (M, 2) -> shape (K, M, 2)
    """
    poses = np.asarray(poses, dtype=float)
    d = np.asarray(points, dtype=float)[None, :, :] - poses[:, None, :2]
    # r = sqrt(dx^2 + dy^2), phi = atan2(dy, dx) - theta
    return np.stack([np.hypot(d[..., 0], d[..., 1]),
                     wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2])], axis=-1)


def in_view(z: ArrayLike, max_range: float, fov: float) -> np.ndarray:
    """Which range-bearing pairs a sensor sees: range < max_range, |bearing| <= fov / 2.

    z : shape (..., 2); fov in radians -> shape (...) bool
    """
    z = np.asarray(z, dtype=float)
    return (z[..., 0] < max_range) & (np.abs(z[..., 1]) <= fov / 2)


def landmarks_in_view(poses: ArrayLike, points: ArrayLike, max_range: float, fov: float
                      ) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each pose, the points its sensor sees (``in_view``) and their noise-free range
    and bearing, the values ``polar`` gives. Only the pairs within ``max_range`` along
    both axes are measured: in a large world a robot is near a few of the points, and
    measuring every pair grew with the robots times the points.

    poses : shape (K, 3); points : shape (M, 2) -> for each pose (ids, z): ids shape (n,)
    int32 ascending, z shape (n, 2)
    """
    poses = np.asarray(poses, dtype=float)
    x, y = np.ascontiguousarray(np.asarray(points, dtype=float).reshape(-1, 2).T)
    dx, dy = x[None, :] - poses[:, 0, None], y[None, :] - poses[:, 1, None]  # (K, M)
    k, m = np.nonzero((np.abs(dx) <= max_range) & (np.abs(dy) <= max_range))
    dx, dy = dx[k, m], dy[k, m]  # by pose, then point
    z = np.stack([np.hypot(dx, dy), wrap_angle(np.arctan2(dy, dx) - poses[k, 2])], axis=-1)
    seen = in_view(z, max_range, fov)
    k, m, z = k[seen], m[seen].astype(np.int32), z[seen]
    ends = np.searchsorted(k, np.arange(len(poses) + 1)).tolist()
    return [(m[a:b], z[a:b]) for a, b in itertools.pairwise(ends)]


def add_noise(z: ArrayLike, sigmas: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Measurements plus independent Gaussian noise, one sigma per column.

    Column 0 is a range, the others angles (wrapped to [-pi, pi)). A range pushed below
    zero by the noise is reflected with its bearing (column 1) turned by pi: the same
    point, with a valid range.
    z : shape (n, c), c >= 2; sigmas : shape (c,) -> shape (n, c)
    """
    z = np.asarray(z, dtype=float)
    noisy = z + rng.standard_normal(z.shape) * np.asarray(sigmas, dtype=float)
    behind = noisy[:, 0] < 0
    noisy[:, 0] = np.abs(noisy[:, 0])
    noisy[:, 1] += np.where(behind, np.pi, 0.0)
    noisy[:, 1:] = wrap_angle(noisy[:, 1:])
    return noisy


def robot_detections(poses: ArrayLike, max_range: float,
                     fov: float) -> tuple[np.ndarray, np.ndarray]:
    """What each robot's detector sees of the others, noise-free.

    poses : shape (K, 3); fov in radians
    -> detects : shape (K, K) bool, ``detects[a, b]`` when a sees b (never a itself);
       meas : shape (K, K, 3) range, bearing and relative heading ``th_b - th_a`` of b
       as a would measure them
    """
    poses = np.asarray(poses, dtype=float)
    z = polar(poses, poses[:, :2])
    detects = in_view(z, max_range, fov) & ~np.eye(len(poses), dtype=bool)
    heading = wrap_angle(poses[None, :, 2] - poses[:, None, 2])
    return detects, np.concatenate([z, heading[..., None]], axis=-1)
