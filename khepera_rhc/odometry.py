"""Dead reckoning of the axle centre from int32 encoder counts."""

from __future__ import annotations

import math

import numpy as np

from drivers.protocol import encoder_delta
from khepera_rhc.params import RobotParams


def wrap_heading(theta: float) -> float:
    """theta in (-pi, pi]: a heading kept there never grows to where a float loses its precision."""
    if not math.isfinite(theta):
        return theta  # left for the loop's check of the pose: a non-finite pose stops the run
    wrapped = math.remainder(theta, 2 * math.pi)
    return math.pi if wrapped <= -math.pi else wrapped


def arc_step(pose: np.ndarray, left: float, right: float, wheel_distance: float) -> np.ndarray:
    """Advance a pose by wheel travels (m), assuming constant wheel speeds over the step.

    Midpoint heading with the exact chord length of the arc (sinc factor): exact for constant speeds,
    which is what the robot does between two commands.
    """
    x, y, theta = pose
    distance = (left + right) / 2
    turn = (right - left) / wheel_distance
    half = turn / 2
    chord = distance * (math.sin(half) / half if abs(half) > 1e-9 else 1.0 - half * half / 6)
    heading = theta + half
    return np.array([x + chord * math.cos(heading), y + chord * math.sin(heading), wrap_heading(theta + turn)])


class Odometry:
    """Pose estimate updated from successive encoder readings (left, right) in pulses."""

    def __init__(self, robot: RobotParams, start_pose: tuple[float, float, float], counts: tuple[int, int]):
        self.robot = robot
        self.pose = np.array([*start_pose[:2], wrap_heading(start_pose[2])], dtype=float)
        self.counts = counts

    def update(self, counts: tuple[int, int]) -> np.ndarray:
        step_left, step_right = self.robot.metres_per_pulse_wheels
        left = encoder_delta(counts[0], self.counts[0]) * step_left
        right = encoder_delta(counts[1], self.counts[1]) * step_right
        self.counts = counts
        self.pose = arc_step(self.pose, left, right, self.robot.wheel_distance)
        return self.pose
