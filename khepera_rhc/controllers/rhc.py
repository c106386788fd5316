"""The paper's controller: feedback linearization of point B plus an LMI receding-horizon law.

Offline (Proposition 1, problem (20)): the worst-case input ball of radius r_u gives an invariant
ellipsoid E0 = {xi : xi' Q0^-1 xi <= 1} and a gain K0 = Y0 Q0^-1 admissible for every orientation.
Online (Proposition 2, problem (23)): at each step the exact input rhombus H(theta(k)) u <= 1 replaces the
ball, and Q_k <= Q0 keeps the new ellipsoid inside E0, so (Q0, Y0) is always feasible: it is the fallback.
The law (24): u = -Y Q^-1 xi, [v, omega] = T_FL(theta) u, [w_R, w_L] = T^-1 [v, omega].
"""

from __future__ import annotations

import importlib.util
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol  # Any: TOML overrides, checked by params.override

import numpy as np

from khepera_rhc.controllers import lmi20
from khepera_rhc.controllers.base import Command, saturated_command, unicycle_matrix, wheels_from_unicycle
from khepera_rhc.controllers.lmi23 import (
    Array,
    Instance,
    Solution,
    Weights,
    certify,
    scaled_instance,
    strictly_feasible_point,
)
from khepera_rhc.errors import UsageError, install_hint
from khepera_rhc.params import RobotParams, check_range, check_weight, override
from khepera_rhc.reference import ReferenceWindow

log = logging.getLogger(__name__)

SOLVERS = ("ipm", "clarabel", "cvxpy")


class OnlineSolver(Protocol):
    """A solve path for the scaled problem (23): a candidate (Q, Y, gamma), certified by the controller."""

    last_status: str
    last_iterations: int

    def solve(self, instance: Instance, start: Solution) -> Solution | None: ...


# m: an error this small is none; the scaled problem divides by its square, which would underflow to 0
ON_REFERENCE = 1e-100
B_RANGE = (0.01, 0.3)  # m
VISION_RADIUS_RANGE = (0.05, 5.0)  # m
QX_RANGE = (1e-3, 1e3)  # eigenvalues of Qx
QU_RANGE = (1e-6, 1.0)  # eigenvalues of Qu: above, Qu outweighs the error and the robot barely moves


@dataclass(frozen=True)
class RHCParams:
    b: float = 0.1  # m, distance of point B ahead of the axle centre
    Qx: tuple[tuple[float, float], tuple[float, float]] = ((1.0, 0.0), (0.0, 1.0))
    Qu: tuple[tuple[float, float], tuple[float, float]] = ((0.001, 0.0), (0.0, 0.001))
    # The paper gives no vision radius d_r: 1 m covers every error of its two trajectories
    # (the eight starts 0.6 m from r(0)) with room to spare.
    vision_radius: float = 1.0  # m, d_r of Assumption 1
    # "ipm": the structured interior-point method (ipm.py, needs numba; without it "clarabel" is used);
    # "clarabel": Clarabel called directly (fast_lmi.py); "cvxpy": plain problem.solve(), the reference.
    # Every path solves the |xi|-scaled problem and every solution is certified before it is applied.
    solver: str = "ipm"

    def validate(self, where: str) -> None:
        # Beyond these the offline problem (20) has no solution or its numbers overflow (docs/interface.md).
        check_range(f"{where}.b", self.b, *B_RANGE, "m")
        check_range(f"{where}.vision_radius", self.vision_radius, *VISION_RADIUS_RANGE, "m")
        check_weight(self.Qx, f"{where}.Qx", *QX_RANGE)
        check_weight(self.Qu, f"{where}.Qu", *QU_RANGE)
        if self.solver not in SOLVERS:
            raise UsageError(f"{where}.solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")


def input_ball_radius(robot: RobotParams, b: float) -> float:
    """r_u of (12)/(15): the largest ball inside the input rhombus for every orientation (with unequal
    wheels, that of the smaller wheel's rhombus, which lies inside the true one)."""
    w, r, d = robot.max_wheel_rad_s, min(robot.radius_left, robot.radius_right), robot.wheel_distance
    return 2 * w * r * b / math.sqrt(4 * b**2 + d**2)


def linearizing_matrix(theta: float, b: float) -> Array:
    """T_FL(theta) of (7): [v, omega] = T_FL u."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s / b, c / b]])


def input_constraint_rows(robot: RobotParams, theta: float, b: float) -> Array:
    """Rows 3 and 4 of H(theta) = H_d T^-1 T_FL(theta) (9)-(10); rows 1 and 2 are their negatives."""
    t_inv = np.linalg.inv(unicycle_matrix(robot))
    return np.asarray(t_inv @ linearizing_matrix(theta, b) / robot.max_wheel_rad_s, dtype=float)


def weights(robot: RobotParams, params: RHCParams) -> Weights:
    return Weights.of(robot.sample_time, np.array(params.Qx, dtype=float), np.array(params.Qu, dtype=float))


def solve_offline(robot: RobotParams, params: RHCParams, xi0: Array) -> Solution:
    """Problem (20) of Proposition 1: in cvxpy on the plain reference path (`solver = "cvxpy"`), as conic
    data handed to Clarabel otherwise (lmi20.py: the same problem, without cvxpy's 1.2 s import)."""
    problem = (weights(robot, params), input_ball_radius(robot, params.b), params.vision_radius, xi0)
    if params.solver == "cvxpy":
        from khepera_rhc.controllers import lmi_cvxpy

        return lmi_cvxpy.solve_offline(*problem)
    return lmi20.solve_offline(*problem)


def numba_available() -> bool:
    return importlib.util.find_spec("numba") is not None


def online_solver(solver: str, problem_weights: Weights) -> OnlineSolver:
    """The solve path by name; "ipm" needs numba (loaded, or compiled and cached, here: never in the loop)."""
    if solver == "ipm":
        from khepera_rhc.controllers import ipm

        ipm.warm_up(problem_weights)
        return ipm.IpmOnlineProblem(problem_weights)
    if solver == "clarabel":
        from khepera_rhc.controllers.fast_lmi import FastOnlineProblem

        return FastOnlineProblem(problem_weights)
    from khepera_rhc.controllers import lmi_cvxpy

    return lmi_cvxpy.PlainOnlineProblem(problem_weights)


class RecedingHorizonController:
    """`rhc` (online law (23)-(24)) or, with online=False, `rhc-offline` (law (21) alone)."""

    horizon = 0

    def __init__(self, robot: RobotParams, params: RHCParams, online: bool = True):
        self.robot = robot
        self.params = params
        self.online = online
        self.name = "rhc" if online else "rhc-offline"
        self.weights = weights(robot, params)
        self.offline: Solution | None = None
        self._problem: OnlineSolver | None = None
        # The solve path in use: params.solver, or "clarabel" when "ipm" is asked for without numba.
        self.solver = params.solver
        # What the last online step applied: the certified scaled solution and |xi| (None: offline gain).
        self.last_solution: Solution | None = None
        self.last_scale = 0.0
        self.last_candidate = False  # the solver returned a candidate (certified or not)
        # T^-1 / W: H(theta)[2:4] = wheel_rows T_FL(theta)
        self._wheel_rows = np.linalg.inv(unicycle_matrix(robot)) / robot.max_wheel_rad_s

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        xi0 = reference.current - np.asarray(pose[:2], dtype=float)
        self.offline = solve_offline(self.robot, self.params, xi0)
        if self.online:
            self._problem = self._make_online_problem()
            # One solve and certificate now: whatever loads or compiles on first use (numba's cache,
            # cvxpy's canonicalization) is paid in this offline stage, never in step 0 of the loop.
            self.gain(0.0, 0.5 * xi0 if np.hypot(*xi0) > 0 else np.array([1e-3, 0.0]))
            self.last_solution, self.last_candidate = None, False

    def _make_online_problem(self) -> OnlineSolver:
        if self.solver == "ipm" and not numba_available():
            log.warning("rhc: numba is not installed; solving (23) with Clarabel (%s)", install_hint("numba"))
            self.solver = "clarabel"
        return online_solver(self.solver, self.weights)

    def gain(self, theta: float, xi: Array) -> tuple[Array, str]:
        """The gain Y Q^-1 applied at this step and the row status."""
        assert self.offline is not None, "start() must be called before step()"
        self.last_solution = None
        self.last_candidate = False
        if not self.online:
            return self.offline.gain, "ok"
        xi = np.asarray(xi, dtype=float)
        scale = math.hypot(xi[0], xi[1])
        if not math.isfinite(scale):
            return self.offline.gain, "fallback"
        if scale < ON_REFERENCE:
            return self.offline.gain, "ok"  # on the reference: u = -K xi = 0 for any gain
        certified_step = getattr(self._problem, "certified_step", None)
        if certified_step is not None:
            # the ipm path: instance, start, solve, the same certificate and the gain in one compiled call
            solution, gain, self.last_candidate = certified_step(
                theta, xi, self._wheel_rows, self.params.b, self.offline.Q
            )
            if solution is None or gain is None or not np.all(np.isfinite(gain)):
                return self.offline.gain, "fallback"
            self.last_solution = solution
            self.last_scale = scale
            return gain, "ok"
        instance = scaled_instance(xi, input_constraint_rows(self.robot, theta, self.params.b), self.offline.Q)
        interior = strictly_feasible_point(instance, self.weights)
        if interior is None:
            return self.offline.gain, "fallback"  # xi outside E0: (23) is infeasible
        assert self._problem is not None
        candidate = self._problem.solve(instance, interior)
        self.last_candidate = candidate is not None
        solution = None if candidate is None else certify(instance, self.weights, candidate, interior)
        if solution is None:
            return self.offline.gain, "fallback"
        gain = solution.gain
        if not np.all(np.isfinite(gain)):
            return self.offline.gain, "fallback"
        self.last_solution = solution
        self.last_scale = scale
        return gain, "ok"

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        assert self.offline is not None, "start() must be called before step()"
        theta = float(pose[2])
        xi = reference.current - np.asarray(pose[:2], dtype=float)
        gain, status = self.gain(theta, xi)
        u = -gain @ xi
        v, omega = linearizing_matrix(theta, self.params.b) @ u
        solution = self.last_solution
        ellipsoid = self.offline.Q if solution is None else solution.Q * self.last_scale**2
        if status == "fallback" or not self.online:
            # K0 respects the limit only inside E0; outside it (Assumption 1 broken) saturate.
            saturated = saturated_command(self.robot, v, omega, status)
            return replace(saturated, ellipsoid_q=ellipsoid, ellipsoid_centre=reference.current)
        demand = wheels_from_unicycle(self.robot, v, omega)
        return Command(demand, demand, status, ellipsoid_q=ellipsoid, ellipsoid_centre=reference.current)


def _params(overrides: Mapping[str, Any], name: str) -> RHCParams:
    params: RHCParams = override(RHCParams(), overrides, f"controller.{name}")
    params.validate(f"controller.{name}")
    return params


def online_params(overrides: Mapping[str, Any]) -> RHCParams:
    """[controller.rhc] checked: keys, types and ranges."""
    return _params(overrides, "rhc")


def offline_params(overrides: Mapping[str, Any]) -> RHCParams:
    """[controller.rhc-offline] checked: keys, types and ranges."""
    return _params(overrides, "rhc-offline")


def make_online(robot: RobotParams, overrides: Mapping[str, Any]) -> RecedingHorizonController:
    return RecedingHorizonController(robot, _params(overrides, "rhc"), online=True)


def make_offline(robot: RobotParams, overrides: Mapping[str, Any]) -> RecedingHorizonController:
    return RecedingHorizonController(robot, _params(overrides, "rhc-offline"), online=False)
