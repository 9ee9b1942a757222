"""SE(2) poses (x, y, theta): compose, inverse, relative pose, and moving points and
covariances between frames. Every function broadcasts over leading dimensions."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    a : array-like, shape (...)  ->  array, shape (...)
    """
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊕ b: pose b, given in the frame of pose a, expressed in a's parent frame.

    a, b : array-like, shape (..., 3)  ->  array, shape (..., 3)
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = wrap_angle(a[..., 2] + b[..., 2])
    return out


def inverse(a: np.ndarray) -> np.ndarray:
    """⊖a: the pose whose composition with a is the identity.

    a : array-like, shape (..., 3)  ->  array, shape (..., 3)
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(a.shape)
    out[..., 0] = -c * a[..., 0] - s * a[..., 1]
    out[..., 1] = s * a[..., 0] - c * a[..., 1]
    out[..., 2] = wrap_angle(-a[..., 2])
    return out


def relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """⊖a ⊕ b: pose b expressed in the frame of pose a.

    a, b : array-like, shape (..., 3)  ->  array, shape (..., 3)
    """
    return compose(inverse(a), b)


def rotation(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrices.

    theta : array-like, shape (...)  ->  array, shape (..., 2, 2)
    """
    theta = np.asarray(theta, dtype=float)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points given in frame T, expressed in T's parent frame.

    T : array-like, shape (3,);  pts : array, shape (..., 2)  ->  array, shape (..., 2)
    """
    c, s = np.cos(T[2]), np.sin(T[2])
    out = np.empty(np.shape(pts))
    out[..., 0] = T[0] + c * pts[..., 0] - s * pts[..., 1]
    out[..., 1] = T[1] + s * pts[..., 0] + c * pts[..., 1]
    return out


def transform_covs(T: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Point covariances rotated by T's heading: R C R^T.

    T : array-like, shape (3,);  covs : array, shape (..., 2, 2)  ->  array, shape (..., 2, 2)
    """
    R = rotation(T[2])
    out = R @ covs @ R.T
    return 0.5 * (out + np.swapaxes(out, -1, -2))


def circular_mean(angles: np.ndarray, weights: np.ndarray, axis: int = 0) -> np.ndarray:
    """Weighted mean of angles on the circle.

    angles, weights : array, shape (...); the mean is taken over ``axis``.
    """
    return np.arctan2((weights * np.sin(angles)).sum(axis), (weights * np.cos(angles)).sum(axis))


def mean_pose(poses: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean of poses (circular in heading).

    poses : array, shape (N, 3);  weights : array, shape (N,), summing to 1  ->  shape (3,)
    """
    xy = weights @ poses[:, :2]
    return np.array([xy[0], xy[1], circular_mean(poses[:, 2], weights)])


def pose_from_detection(det: np.ndarray) -> np.ndarray:
    """The detected robot's pose in the detector's body frame.

    det : array, shape (..., 3): range, bearing, relative heading  ->  shape (..., 3)
    """
    det = np.asarray(det, dtype=float)
    out = np.empty(det.shape)
    out[..., 0] = det[..., 0] * np.cos(det[..., 1])
    out[..., 1] = det[..., 0] * np.sin(det[..., 1])
    out[..., 2] = wrap_angle(det[..., 2])
    return out
