"""[12] Klancar & Skrjanc 2007: unconstrained MPC on the tracking-error model with a desired error decay.

Error in the robot frame, e = [e_x, e_y, e_th] (r - p_c rotated into the robot frame, theta_r - theta).
The command is feedforward plus feedback, u = u_F + u_B with u_F = [v_r cos(e_th), omega_r], and the
error model linearized along the reference is

    e(k+1) = A(k) e(k) + B u_B(k),   A(k) = I + Ts [[0, omega_r, 0], [-omega_r, 0, v_r], [0, 0, 0]],
                                     B = Ts [[-1, 0], [0, 0], [0, -1]]

with A(k+i) taken from the reference rows k+i of the window (in Experiment 2 they are all r(k)'s). Over
Np steps the predicted errors are E = F e + G U; the cost sum_i ||Ar^i e - e(k+i)||^2_Qx + ||u_B||^2_Qu has
the closed form U = (G' Q G + R)^-1 G' Q (stack(Ar^i) - F) e, of which the first input is applied.

Sign: e_x' = omega e_y + v_r cos(e_th) - v and e_th' = omega_r - omega, so this B goes with u = u_F + u_B,
i.e. v = v_r cos(e_th) + u_B1, omega = omega_r + u_B2 (the same command as B = +Ts[[1, 0], [0, 0], [0, 1]]
with v = v_r cos(e_th) - u_B1). Pairing B = -Ts[...] with v = v_r cos(e_th) - u_B1 feeds the error back
with the wrong sign: the robot runs away from the eight.

As published, the feedforward is applied; the authors' public MATLAB class (Khepera4.m of
cristiri/FL-RHC-KheperaIV, `Klancar_trajectory_tracking`) drops it and sends the feedback term alone. The
law ignores the wheel limits; as in that code and in the paper ("wheel speeds saturated"), each wheel
speed is clipped to +-W on its own (`clip_wheels`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any  # Any: TOML overrides, checked by params.override

import numpy as np

from khepera_rhc.controllers.base import Command, clip_wheels, wheels_from_unicycle
from khepera_rhc.controllers.tracking import (
    MpcWeights,
    prediction_matrices,
    require,
    require_horizon,
    robot_frame_error,
)
from khepera_rhc.params import RobotParams, override
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray
SECTION = "controller.klancar-mpc"
MAX_HORIZON = 30  # a closed-form step of this size fits a 0.15 s step with room (docs/performance.md)


@dataclass(frozen=True)
class Params(MpcWeights):
    decay: tuple[tuple[float, ...], ...] = ((0.65, 0.0, 0.0), (0.0, 0.65, 0.0), (0.0, 0.0, 0.65))  # Ar

    def validate(self) -> None:
        self.validate_weights(SECTION, MAX_HORIZON)
        radius = float(np.max(np.abs(np.linalg.eigvals(np.array(self.decay)))))
        require([(radius < 1, f"{SECTION}.decay (Ar) must have all eigenvalues inside the unit circle")])


class KlancarMpc:
    name = "klancar-mpc"

    def __init__(self, robot: RobotParams, params: Params = Params()):
        self.robot = robot
        self.params = params
        self.horizon = params.horizon
        ts = robot.sample_time
        self._b = ts * np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
        self._q, self._r = params.stacked()
        decay = np.array(params.decay)
        self._decay_stack = np.vstack([np.linalg.matrix_power(decay, i) for i in range(1, self.horizon + 1)])

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        """Stateless."""

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        require_horizon(reference, self.horizon, self.name)
        e = robot_frame_error(pose, reference)
        u_b = self.feedback(e, reference.speed[: self.horizon], reference.turn_rate[: self.horizon])
        v = float(reference.speed[0]) * math.cos(e[2]) + u_b[0]
        omega = float(reference.turn_rate[0]) + u_b[1]
        demand = wheels_from_unicycle(self.robot, v, omega)
        return Command(wheels=clip_wheels(self.robot, demand), demand=demand)

    def feedback(self, e: Array, speed: Array, turn_rate: Array) -> Array:
        """u_B(k), the first input of the closed-form optimum along the reference speeds and turn rates."""
        f, g = prediction_matrices(self._error_dynamics(speed, turn_rate), np.broadcast_to(self._b, (len(speed), 3, 2)))
        gq = g.T @ self._q
        inputs = np.linalg.solve(gq @ g + self._r, gq @ ((self._decay_stack - f) @ e))
        return inputs[:2]

    def _error_dynamics(self, speed: Array, turn_rate: Array) -> Array:
        ts = self.robot.sample_time
        a = np.tile(np.eye(3), (len(speed), 1, 1))
        a[:, 0, 1] = ts * turn_rate
        a[:, 1, 0] = -ts * turn_rate
        a[:, 1, 2] = ts * speed
        return a


def params(overrides: Mapping[str, Any]) -> Params:
    """[controller.klancar-mpc] checked: keys, types and ranges."""
    checked: Params = override(Params(), overrides, SECTION)
    checked.validate()
    return checked


def make(robot: RobotParams, overrides: Mapping[str, Any]) -> KlancarMpc:
    return KlancarMpc(robot, params(overrides))
