"""Ground-truth motion: the bicycle model (eq. 37) and a waypoint-following driver.

The driver steers like Tim Bailey's FastSLAM simulator (``compute_steering``): turn
toward the current waypoint, the steering change limited per control step and the
steering angle limited in size; a waypoint is reached within ``reach`` metres. A route
is closed: the waypoints, then back to the start, ``loops`` times; then the robot stops.

Control runs one robot and one control step at a time (a feedback loop cannot be
vectorised over time, and for a handful of robots plain floats are several times faster
than numpy); ``wrap_angle`` is the array form used by the sensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

TAU = 2.0 * math.pi


def wrap_angle(a: ArrayLike) -> np.ndarray:
    """Angles wrapped to [-pi, pi).

    a : array-like, any shape -> array, same shape
    """
    w = np.mod(np.asarray(a, dtype=float) + np.pi, TAU)
    # mod can round a tiny negative up to exactly 2 pi: keep the range half-open
    return np.where(w < TAU, w, 0.0) - np.pi


def wrap(a: float) -> float:
    """One angle wrapped to [-pi, pi) (the float form of ``wrap_angle``)."""
    r = math.remainder(a, TAU)  # exact, in [-pi, pi]
    return -math.pi if r >= math.pi else r


class Pose(NamedTuple):
    """A planar pose: position in metres, heading in radians."""

    x: float
    y: float
    th: float


def bicycle_step(pose: Pose, v: float, steer: float, dt: float, wheelbase: float) -> Pose:
    """One noise-free control step of the bicycle model (eq. 37); heading wrapped."""
    # x' = x + v dt cos(G + th), y' = y + v dt sin(G + th), th' = th + v dt sin(G) / h
    return Pose(pose.x + v * dt * math.cos(steer + pose.th),
                pose.y + v * dt * math.sin(steer + pose.th),
                wrap(pose.th + v * dt * math.sin(steer) / wheelbase))


def steer_towards(pose: Pose, target: tuple[float, float], steer: float, max_steer: float,
                  max_delta: float) -> float:
    """The new steering angle toward ``target`` (Bailey's ``compute_steering``).

    The wanted change ``wrap(atan2(dy, dx) - th - G)`` is limited to ``max_delta`` in
    size, then the angle to ``max_steer``.
    """
    delta = wrap(math.atan2(target[1] - pose.y, target[0] - pose.x) - pose.th - steer)
    steer += min(max(delta, -max_delta), max_delta)
    return min(max(steer, -max_steer), max_steer)


@dataclass(frozen=True)
class Route:
    """A closed route: ``points`` (shape (P, 2) as tuples) are the waypoints followed
    by the start position, driven ``loops`` times."""

    points: tuple[tuple[float, float], ...]
    loops: int

    @classmethod
    def closed(cls, start: Pose, waypoints: tuple[tuple[float, float], ...],
               loops: int) -> Route:
        """The route through ``waypoints`` and back to ``start``."""
        return cls((*waypoints, (start.x, start.y)), loops)


@dataclass(frozen=True)
class Controller:
    """The waypoint controller's settings; angles in radians, ``max_delta`` per step."""

    speed: float
    dt: float
    wheelbase: float
    max_steer: float
    max_delta: float
    reach: float = 1.0


class Drive(NamedTuple):
    """A robot's true state on its route: pose, steering angle, index of the next route
    point, loops completed."""

    pose: Pose
    steer: float = 0.0
    target: int = 0
    loops_done: int = 0

    def finished(self, route: Route) -> bool:
        """Whether the robot has driven all its loops of ``route``."""
        return self.loops_done >= route.loops


def control_step(state: Drive, route: Route, ctl: Controller) -> tuple[Drive, float, float]:
    """One control step: advance along the route, steer, move.

    -> the new state and the true controls applied, speed and steering angle
    """
    if state.finished(route):
        return state, 0.0, state.steer  # stopped where it finished
    target, loops_done = state.target, state.loops_done
    tx, ty = route.points[target]
    if (tx - state.pose.x) ** 2 + (ty - state.pose.y) ** 2 < ctl.reach**2:
        target += 1
        if target == len(route.points):
            target, loops_done = 0, loops_done + 1
            if loops_done >= route.loops:
                return Drive(state.pose, state.steer, target, loops_done), 0.0, state.steer
    steer = steer_towards(state.pose, route.points[target], state.steer, ctl.max_steer,
                          ctl.max_delta)
    pose = bicycle_step(state.pose, ctl.speed, steer, ctl.dt, ctl.wheelbase)
    return Drive(pose, steer, target, loops_done), ctl.speed, steer


def drive(state: Drive, route: Route, ctl: Controller, n: int) -> tuple[Drive, np.ndarray]:
    """``n`` control steps -> the new state and the true controls (v, steer), shape (n, 2)."""
    controls = []
    for _ in range(n):
        state, v, steer = control_step(state, route, ctl)
        controls.append((v, steer))
    return state, np.array(controls, dtype=float).reshape(n, 2)
