"""[9] Blazic 2011: a Lyapunov-based tracking law for the unicycle.

With e_x, e_y the error r - p_c in the robot frame, e_th = theta_r - theta (wrapped), e_s = sin(e_th) and
e_c = cos(e_th) - 1:

    v     = v_r cos(e_th) + kx e_x
    omega = omega_r + k v_r e_y (1 + e_c/a)^2 + ks e_s ((1 + e_c/a)^2)^n

then brought into the (v, omega) rhombus with `saturate_unicycle` (the law ignores the wheel limits).
a > 2 keeps 1 + e_c/a > 0 for every e_th (e_c lies in [-2, 0]).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any  # Any: TOML overrides, checked by params.override

import numpy as np

from khepera_rhc.controllers.base import Command, saturated_command
from khepera_rhc.controllers.tracking import check_gains, require, robot_frame_error
from khepera_rhc.params import RobotParams, check_range, override
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray
SECTION = "controller.blazic"


@dataclass(frozen=True)
class Params:
    k: float = 5.0
    kx: float = 0.5
    ks: float = 5.0
    n: int = 2
    a: float = 7.0

    def validate(self) -> None:
        check_gains(SECTION, {"k": self.k, "kx": self.kx, "ks": self.ks})
        require([(1 <= self.n <= 10, f"{SECTION}.n must be an integer from 1 to 10, got {self.n}")])
        # a > 2 keeps 1 + (cos(e_th) - 1)/a > 0
        check_range(f"{SECTION}.a", self.a, 2.0, 1000.0, above=True)


class Blazic:
    name = "blazic"
    horizon = 0

    def __init__(self, robot: RobotParams, params: Params = Params()):
        self.robot = robot
        self.params = params

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        """Stateless."""

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        p = self.params
        e_x, e_y, e_th = robot_frame_error(pose, reference)
        v_r, omega_r = float(reference.speed[0]), float(reference.turn_rate[0])
        shaping = (1 + (math.cos(e_th) - 1) / p.a) ** 2
        v = v_r * math.cos(e_th) + p.kx * e_x
        omega = omega_r + p.k * v_r * e_y * shaping + p.ks * math.sin(e_th) * shaping**p.n
        return saturated_command(self.robot, v, omega)


def params(overrides: Mapping[str, Any]) -> Params:
    """[controller.blazic] checked: keys, types and ranges."""
    checked: Params = override(Params(), overrides, SECTION)
    checked.validate()
    return checked


def make(robot: RobotParams, overrides: Mapping[str, Any]) -> Blazic:
    return Blazic(robot, params(overrides))
