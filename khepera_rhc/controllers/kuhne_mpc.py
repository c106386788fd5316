"""[4] Kuhne, Lages, Gomes da Silva 2004: linear time-varying MPC on the error model, a QP every step.

State x~ = [x - x_r, y - y_r, theta - theta_r] (angle wrapped), input u~ = [v - v_r, omega - omega_r]; the
unicycle linearized along the reference and discretized with Ts:

    x~(k+1) = A(k) x~(k) + B(k) u~(k),
    A(k) = [[1, 0, -Ts v_r sin(theta_r)], [0, 1, Ts v_r cos(theta_r)], [0, 0, 1]],
    B(k) = Ts [[cos(theta_r), 0], [sin(theta_r), 0], [0, 1]]

evaluated on the reference rows k..k+Np-1 of the window. The QP

    minimize  sum_{j=1..Np} x~(k+j)' Qx x~(k+j) + u~(k+j-1)' Qu u~(k+j-1)
    subject to |T^-1 (u_r(k+j) + u~(k+j))| <= W   (both wheels, j = 0..Np-1)

is condensed (x~ = F x~(k) + G U) and built once with cvxpy Parameters (DPP), so a step only writes the
parameter values and calls the solver. Applied: the reference feedforward plus the first optimized
deviation, u_r(k) + u~(k), as published (the authors' public MATLAB class, Khepera4.m of
cristiri/FL-RHC-KheperaIV, `Kuhne_trajectory_tracking`, sends the first optimized input u~(k) alone as
(v, omega)). The constraints make the command admissible; it
still passes through `saturate_unicycle`, which only trims the solver's tolerance-sized violations. If
the solver fails, the feedforward u_r(k) is sent saturated, with status "fallback". The QP is always
feasible (u~ = -u_r stops the robot), so a fallback means a numerical breakdown.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any  # Any: TOML overrides, checked by params.override

import cvxpy as cp
import numpy as np
from cvxpy.atoms.sum_squares import sum_squares

from khepera_rhc.controllers.base import Command, saturated_command, unicycle_matrix, wrap_angle
from khepera_rhc.controllers.tracking import MpcWeights, prediction_matrices, require_horizon
from khepera_rhc.params import RobotParams, override
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray
SECTION = "controller.kuhne-mpc"
MAX_HORIZON = 20  # a QP of this size fits a 0.15 s step with room (docs/performance.md)
# Clarabel (interior point). The cost is tiny (~1e-5), so the defaults (gap 1e-8, KKT ratio 1e-6) leave
# ~1e-8 m/s in the input; these bring it to ~1e-12, enough to check against a closed form.
SOLVER = cp.CLARABEL
SOLVER_OPTIONS = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-9}
SOLVED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)  # "inaccurate" is still a near-optimal, near-feasible point


@dataclass(frozen=True)
class Params(MpcWeights):
    def validate(self) -> None:
        self.validate_weights(SECTION, MAX_HORIZON)


class KuhneMpc:
    name = "kuhne-mpc"

    def __init__(self, robot: RobotParams, params: Params = Params()):
        self.robot = robot
        self.params = params
        self.horizon = n = params.horizon
        self._state_root = np.kron(np.eye(n), np.linalg.cholesky(np.array(params.state_weight)).T)
        input_root = np.kron(np.eye(n), np.linalg.cholesky(np.array(params.input_weight)).T)
        to_wheels = np.kron(np.eye(n), np.linalg.inv(unicycle_matrix(robot)))
        self._deviation = cp.Variable(2 * n)  # [u~(k); ...; u~(k+Np-1)]
        self._gain = cp.Parameter((3 * n, 2 * n))  # Qx^1/2 G
        self._free = cp.Parameter(3 * n)  # Qx^1/2 F x~(k)
        self._feedforward = cp.Parameter(2 * n)  # [u_r(k); ...]
        wheels = to_wheels @ (self._feedforward + self._deviation)
        cost = sum_squares(self._gain @ self._deviation + self._free) + sum_squares(input_root @ self._deviation)
        limit = robot.max_wheel_rad_s
        self._problem = cp.Problem(cp.Minimize(cost), [wheels <= limit, wheels >= -limit])
        assert self._problem.is_dpp()

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        """No state to reset; one solve here compiles the problem, so step 0 runs at the usual cost."""
        require_horizon(reference, self.horizon, self.name)
        self.deviation(pose, reference)

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        require_horizon(reference, self.horizon, self.name)
        v_r, omega_r = float(reference.speed[0]), float(reference.turn_rate[0])
        deviation = self.deviation(pose, reference)
        if deviation is None:
            return saturated_command(self.robot, v_r, omega_r, status="fallback")
        return saturated_command(self.robot, v_r + deviation[0], omega_r + deviation[1])

    def deviation(self, pose: Array, reference: ReferenceWindow) -> Array | None:
        """u~(k), the first optimized input deviation, or None if the solver failed."""
        n = self.horizon
        speed, heading = reference.speed[:n], reference.heading[:n]
        error = np.array([*(pose[:2] - reference.position[0]), wrap_angle(pose[2] - reference.heading[0])])
        f, g = prediction_matrices(*self._error_model(speed, heading))
        self._gain.value = self._state_root @ g
        self._free.value = self._state_root @ (f @ error)
        self._feedforward.value = np.column_stack([speed, reference.turn_rate[:n]]).ravel()
        try:
            problem: Any = self._problem  # cvxpy's solve is untyped
            problem.solve(solver=SOLVER, **SOLVER_OPTIONS)
        except cp.SolverError:
            return None
        if self._problem.status not in SOLVED or self._deviation.value is None:
            return None
        return np.array(self._deviation.value[:2])

    def _error_model(self, speed: Array, heading: Array) -> tuple[Array, Array]:
        ts = self.robot.sample_time
        c, s = np.cos(heading), np.sin(heading)
        a = np.tile(np.eye(3), (len(speed), 1, 1))
        a[:, 0, 2] = -ts * speed * s
        a[:, 1, 2] = ts * speed * c
        b = np.zeros((len(speed), 3, 2))
        b[:, 0, 0], b[:, 1, 0], b[:, 2, 1] = ts * c, ts * s, ts
        return a, b


def params(overrides: Mapping[str, Any]) -> Params:
    """[controller.kuhne-mpc] checked: keys, types and ranges."""
    checked: Params = override(Params(), overrides, SECTION)
    checked.validate()
    return checked


def make(robot: RobotParams, overrides: Mapping[str, Any]) -> KuhneMpc:
    return KuhneMpc(robot, params(overrides))
