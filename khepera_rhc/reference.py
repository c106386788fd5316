"""What a controller may know of the reference at step k: the paper's Experiments 1 and 2.

Experiment 1: r and its first two derivatives are known over any horizon.
Experiment 2: only the current point r(k) is known (an online planner): the derivatives are estimated by
backward differences of the points seen so far and the preview is held at the current point.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from khepera_rhc.trajectories import Trajectory

Array = np.ndarray
_STILL = 1e-9  # m/s: below this the reference heading is undefined and held


@dataclass(frozen=True)
class ReferenceWindow:
    """Samples k, k+1, ..., k+N of the reference as the controller is allowed to see them.

    Row 0 is the current step. `heading` is continuous (unwrapped) over the whole run.
    """

    t: Array  # (N+1,) s
    position: Array  # (N+1, 2) m
    velocity: Array  # (N+1, 2) m/s
    acceleration: Array  # (N+1, 2) m/s^2
    heading: Array  # (N+1,) rad, theta_r = atan2(y', x')
    speed: Array  # (N+1,) m/s, v_r
    turn_rate: Array  # (N+1,) rad/s, omega_r

    @property
    def current(self) -> Array:
        return self.position[0]

    @property
    def horizon(self) -> int:
        return len(self.t) - 1


def unicycle_reference(velocity: Array, acceleration: Array, previous_heading: float) -> tuple[Array, Array, Array]:
    """v_r, omega_r and an unwrapped theta_r continuing from previous_heading (docs/method.md, section 6)."""
    vx, vy = velocity[:, 0], velocity[:, 1]
    ax, ay = acceleration[:, 0], acceleration[:, 1]
    speed_sq = vx**2 + vy**2
    speed = np.sqrt(speed_sq)
    moving = speed > _STILL
    turn_rate = np.where(moving, (ay * vx - ax * vy) / np.where(moving, speed_sq, 1.0), 0.0)
    heading = np.empty(len(speed))
    last = previous_heading
    for i in range(len(speed)):
        if moving[i]:
            raw = math.atan2(vy[i], vx[i])
            last = raw + 2 * math.pi * round((last - raw) / (2 * math.pi))
        heading[i] = last
    return speed, turn_rate, heading


class ReferenceSource:
    """Serves ReferenceWindow objects step by step; one instance per run (Experiment 2 has memory)."""

    def __init__(self, trajectory: Trajectory, sample_time: float, experiment: int = 1, initial_heading: float = 0.0):
        if experiment not in (1, 2):
            raise ValueError(f"experiment must be 1 or 2, got {experiment}")
        self.trajectory = trajectory
        self.sample_time = sample_time
        self.experiment = experiment
        self._seen: deque[Array] = deque(maxlen=3)  # backward differences need the last three
        self._heading = initial_heading
        self._last_k = -1

    def window(self, k: int, horizon: int = 0) -> ReferenceWindow:
        if k != self._last_k + 1:
            raise ValueError(f"reference steps must be asked in order: expected {self._last_k + 1}, got {k}")
        self._last_k = k
        ts = self.sample_time
        times = (k + np.arange(horizon + 1)) * ts
        if self.experiment == 1:
            position, velocity, acceleration = self.trajectory.sample(times)
        else:
            current = self.trajectory.position(k * ts)
            self._seen.append(current)
            seen = self._seen
            v = (seen[-1] - seen[-2]) / ts if len(seen) >= 2 else np.zeros(2)
            a = (seen[-1] - 2 * seen[-2] + seen[-3]) / ts**2 if len(seen) >= 3 else np.zeros(2)
            rows = horizon + 1
            position = np.tile(current, (rows, 1))
            velocity = np.tile(v, (rows, 1))
            acceleration = np.tile(a, (rows, 1))
        speed, turn_rate, heading = unicycle_reference(velocity, acceleration, self._heading)
        self._heading = float(heading[0])
        return ReferenceWindow(times, position, velocity, acceleration, heading, speed, turn_rate)
