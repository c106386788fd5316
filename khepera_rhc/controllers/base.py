"""What every controller is: pure, pose and reference in, wheel speeds out, no I/O.

Wheel speeds are [w_R, w_L] in rad/s (the paper's order). The loop turns them into integer speed units
(left first on the wire) and clamps them; a controller reports what it asked for before its own
saturation in `demand`, so a run can count how often a law wanted more than the wheels allow.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from khepera_rhc.params import RobotParams
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray


@dataclass(frozen=True)
class Command:
    wheels: Array  # [w_R, w_L] rad/s, what the controller wants sent
    demand: Array  # [w_R, w_L] rad/s the law asked for before its own saturation (== wheels if none)
    status: str = "ok"  # "ok" or "fallback" (the RHC used its offline gain)
    # rhc only, for the recorders: Q_k of the step's invariant ellipsoid {xi : xi' Q^-1 xi <= 1} (m^2), and
    # the reference point it is centred on (the r(k) the law used, which delay compensation moves ahead)
    ellipsoid_q: Array | None = None
    ellipsoid_centre: Array | None = None


class Controller(Protocol):
    name: str
    horizon: int  # how many future reference samples it wants beyond the current one

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        """Called once before step 0 (the RHC solves its offline problem here)."""

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        """pose = [x, y, theta] of the axle centre (odometry)."""


def unicycle_matrix(robot: RobotParams) -> Array:
    """T of (4): [v, omega] = T [w_R, w_L]."""
    r, d = robot.wheel_radius, robot.wheel_distance
    return np.array([[r / 2, r / 2], [r / d, -r / d]])


def wheels_from_unicycle(robot: RobotParams, v: float, omega: float) -> Array:
    """[w_R, w_L] = T^-1 [v, omega]."""
    r, d = robot.wheel_radius, robot.wheel_distance
    return np.array([(v + omega * d / 2) / r, (v - omega * d / 2) / r])


def saturate_unicycle(robot: RobotParams, v: float, omega: float) -> tuple[float, float]:
    """Bring (v, omega) into the rhombus |w_R|, |w_L| <= W: omega first, then v (the authors' saturation)."""
    r, d, w_max = robot.wheel_radius, robot.wheel_distance, robot.max_wheel_rad_s
    omega_max = 2 * w_max * r / d
    omega = float(np.clip(omega, -omega_max, omega_max))
    v_max = r * w_max - d / 2 * abs(omega)
    v = float(np.clip(v, -v_max, v_max))
    return v, omega


def saturated_command(robot: RobotParams, v: float, omega: float, status: str = "ok") -> Command:
    """The wheel speeds of (v, omega) brought into the rhombus, with the unsaturated ones as the demand."""
    return Command(
        wheels=wheels_from_unicycle(robot, *saturate_unicycle(robot, v, omega)),
        demand=wheels_from_unicycle(robot, v, omega),
        status=status,
    )


def clip_wheels(robot: RobotParams, wheels: Array) -> Array:
    """Clip each wheel to +-W on its own (changes the direction of motion, unlike saturate_unicycle)."""
    w_max = robot.max_wheel_rad_s
    clipped: Array = np.clip(wheels, -w_max, w_max)
    return clipped


def wrap_angle(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)
