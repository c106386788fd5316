"""[5] Oriolo, De Luca, Vendittelli 2002: dynamic feedback linearization with PD plus feedforward.

Adding the compensator state xi = v (the linear speed) makes the axle centre p a double integrator,
p'' = u, and the law is

    u = r'' + Kp (r - p) + Kd (r' - p'),   p' = xi [cos(theta), sin(theta)]
    xi(k+1) = xi(k) + Ts (u1 cos(theta) + u2 sin(theta))
    v = xi(k+1),   omega = (u2 cos(theta) - u1 sin(theta)) / xi(k+1)

(the compensator is integrated first, then both v and omega use the new xi: the acceleration of this
step acts over this step's interval). Choices:

- Singularity: omega divides by xi, so |xi| is kept at or above `min_speed` (sign preserved). `start`
  sets xi to the reference speed |r'(0)| (at least `min_speed`): the robot starts forward at the speed it
  has to track, rather than from the singular xi = 0.
- Saturation: the command is brought into the (v, omega) rhombus with `saturate_unicycle` (omega first,
  then v, as the authors' code does), and xi stores the *saturated* v, what the robot actually does, so the
  compensator cannot wind up while the wheels are at their limit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any  # Any: TOML overrides, checked by params.override

import numpy as np

from khepera_rhc.controllers.base import Command, saturate_unicycle, saturated_command
from khepera_rhc.controllers.tracking import check_gains
from khepera_rhc.params import RobotParams, check_range, override
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray
SECTION = "controller.fl-pd"
MIN_SPEED_MAX = 0.1  # m/s


@dataclass(frozen=True)
class Params:
    kp1: float = 1.0
    kp2: float = 1.0
    kd1: float = 0.7
    kd2: float = 0.7
    min_speed: float = 0.01  # m/s, lower bound on |xi| (omega is singular at xi = 0)

    def validate(self) -> None:
        check_gains(SECTION, {"kp1": self.kp1, "kp2": self.kp2, "kd1": self.kd1, "kd2": self.kd2})
        # omega is singular at xi = 0; a floor at the robot's top speed (0.17 m/s) would never let it slow down
        check_range(f"{SECTION}.min_speed", self.min_speed, 0.0, MIN_SPEED_MAX, "m/s", above=True)


class FlPd:
    name = "fl-pd"
    horizon = 0

    def __init__(self, robot: RobotParams, params: Params = Params()):
        self.robot = robot
        self.params = params
        self._kp = np.array([params.kp1, params.kp2])
        self._kd = np.array([params.kd1, params.kd2])
        self._xi = params.min_speed

    @property
    def compensator(self) -> float:
        """xi, the linear speed the law will start the next step from (m/s)."""
        return self._xi

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        self._xi = max(float(reference.speed[0]), self.params.min_speed)

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        heading = np.array([math.cos(pose[2]), math.sin(pose[2])])
        u = (
            reference.acceleration[0]
            + self._kp * (reference.position[0] - pose[:2])
            + self._kd * (reference.velocity[0] - self._xi * heading)
        )
        xi = self._away_from_zero(self._xi + self.robot.sample_time * float(u @ heading))
        omega = float(u[1] * heading[0] - u[0] * heading[1]) / xi
        self._xi = saturate_unicycle(self.robot, xi, omega)[0]  # integrate what the wheels do: no windup
        return saturated_command(self.robot, xi, omega)

    def _away_from_zero(self, xi: float) -> float:
        return math.copysign(max(abs(xi), self.params.min_speed), xi)


def params(overrides: Mapping[str, Any]) -> Params:
    """[controller.fl-pd] checked: keys, types and ranges."""
    checked: Params = override(Params(), overrides, SECTION)
    checked.validate()
    return checked


def make(robot: RobotParams, overrides: Mapping[str, Any]) -> FlPd:
    return FlPd(robot, params(overrides))
