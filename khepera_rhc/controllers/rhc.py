"""The paper's controller: feedback linearization of point B plus an LMI receding-horizon law.

Offline (Proposition 1, problem (20)): the worst-case input ball of radius r_u gives an invariant
ellipsoid E0 = {xi : xi' Q0^-1 xi <= 1} and a gain K0 = Y0 Q0^-1 admissible for every orientation.
Online (Proposition 2, problem (23)): at each step the exact input rhombus H(theta(k)) u <= 1 replaces the
ball, and Q_k <= Q0 keeps the new ellipsoid inside E0, so (Q0, Y0) is always feasible: it is the fallback.
The law (24): u = -Y Q^-1 xi, [v, omega] = T_FL(theta) u, [w_R, w_L] = T^-1 [v, omega].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cvxpy as cp
import numpy as np

from khepera_rhc.controllers.base import Command, saturated_command, unicycle_matrix, wheels_from_unicycle
from khepera_rhc.errors import UsageError
from khepera_rhc.params import RobotParams, check_positive_definite, override
from khepera_rhc.reference import ReferenceWindow

Array = np.ndarray


@dataclass(frozen=True)
class RHCParams:
    b: float = 0.1  # m, distance of point B ahead of the axle centre
    Qx: tuple = ((1.0, 0.0), (0.0, 1.0))
    Qu: tuple = ((0.001, 0.0), (0.0, 0.001))
    # The paper gives no vision radius d_r: 1 m covers every error of its two trajectories
    # (the eight starts 0.6 m from r(0)) with room to spare.
    vision_radius: float = 1.0  # m, d_r of Assumption 1
    # "fast": problem (23) handed to Clarabel directly (fast_lmi.py), the same solution as "cvxpy",
    # the plain problem.solve() path kept as the reference.
    solver: str = "fast"

    def validate(self, where: str) -> None:
        if not self.b > 0:
            raise UsageError(f"{where}.b must be > 0 (m), got {self.b}")
        if not self.vision_radius > 0:
            raise UsageError(f"{where}.vision_radius must be > 0 (m), got {self.vision_radius}")
        check_positive_definite(self.Qx, f"{where}.Qx")
        check_positive_definite(self.Qu, f"{where}.Qu")
        if self.solver not in ("fast", "cvxpy"):
            raise UsageError(f"{where}.solver must be 'fast' or 'cvxpy', got {self.solver!r}")


def input_ball_radius(robot: RobotParams, b: float) -> float:
    """r_u of (12)/(15): the largest ball inside the input rhombus for every orientation."""
    w, r, d = robot.max_wheel_rad_s, robot.wheel_radius, robot.wheel_distance
    return 2 * w * r * b / math.sqrt(4 * b**2 + d**2)


def linearizing_matrix(theta: float, b: float) -> Array:
    """T_FL(theta) of (7): [v, omega] = T_FL u."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s], [-s / b, c / b]])


def input_constraint_rows(robot: RobotParams, theta: float, b: float) -> Array:
    """Rows 3 and 4 of H(theta) = H_d T^-1 T_FL(theta) (9)-(10); rows 1 and 2 are their negatives."""
    t_inv = np.linalg.inv(unicycle_matrix(robot))
    return t_inv @ linearizing_matrix(theta, b) / robot.max_wheel_rad_s


def psd(block: Any) -> Any:
    """A PSD constraint on an expression symmetric by construction (cvxpy wants it explicit)."""
    return (block + block.T) / 2 >> 0


def _invariance_lmi(Q: Any, Y: Any, gamma: Any, Ts: float, sqrt_qx: Array, sqrt_qu: Array) -> Any:
    """(20c)/(23c) with A = I2, B = Ts I2."""
    z = np.zeros((2, 2))
    AQBY = Q + Ts * Y
    return psd(
        cp.bmat(
            [
                [Q, AQBY.T, (sqrt_qx @ Q).T, (sqrt_qu @ Y).T],
                [AQBY, Q, z, z],
                [sqrt_qx @ Q, z, gamma * np.eye(2), z],
                [sqrt_qu @ Y, z, z, gamma * np.eye(2)],
            ]
        )
    )


def _sqrtm(matrix: Any) -> Array:
    values, vectors = np.linalg.eigh(np.array(matrix, dtype=float))
    return vectors @ np.diag(np.sqrt(values)) @ vectors.T


@dataclass(frozen=True)
class OfflineSolution:
    Q: Array
    Y: Array
    gamma: float

    @property
    def gain(self) -> Array:
        """K0 = Y0 Q0^-1: u = -K0 xi."""
        return np.linalg.solve(self.Q.T, self.Y.T).T


def solve_offline(robot: RobotParams, params: RHCParams, xi0: Array) -> OfflineSolution:
    """Problem (20) of Proposition 1."""
    Q = cp.Variable((2, 2), symmetric=True)
    Y = cp.Variable((2, 2))
    gamma = cp.Variable()
    r_u = input_ball_radius(robot, params.b)
    xi = np.asarray(xi0, dtype=float).reshape(2, 1)
    constraints = [
        psd(cp.bmat([[np.ones((1, 1)), xi.T], [xi, Q]])),
        _invariance_lmi(Q, Y, gamma, robot.sample_time, _sqrtm(params.Qx), _sqrtm(params.Qu)),
        psd(cp.bmat([[r_u**2 * np.eye(2), Y], [Y.T, Q]])),
        Q - params.vision_radius**2 * np.eye(2) >> 0,
    ]
    problem = cp.Problem(cp.Minimize(gamma), constraints)
    try:
        problem.solve(solver=cp.CLARABEL)
    except cp.SolverError:
        pass  # reported below with the problem's status
    if problem.status != cp.OPTIMAL:
        outcome = problem.status or "not solved (the solver failed)"
        raise UsageError(
            f"the offline RHC problem (20) is {outcome} for |xi(0)| = {np.linalg.norm(xi):.3f} m, "
            f"d_r = {params.vision_radius} m: start closer to r(0) or change the weights"
        )
    return OfflineSolution(np.array(Q.value), np.array(Y.value), float(gamma.value))


@dataclass(frozen=True)
class OnlineModel:
    """Problem (23) as one cvxpy problem with Parameters `xi` (2x1) and `rows` (rows 3 and 4 of H(theta)).

    Both solve paths (OnlineProblem here, FastOnlineProblem in fast_lmi.py) are built from this one
    definition."""

    problem: cp.Problem
    Q: cp.Variable
    Y: cp.Variable
    gamma: cp.Variable
    xi: cp.Parameter
    rows: cp.Parameter


def online_model(robot: RobotParams, params: RHCParams, offline: OfflineSolution) -> OnlineModel:
    """Problem (23): minimize gamma s.t. (23a), (23c), (23d) for rows 3 and 4 of H(theta), (23e)."""
    Q = cp.Variable((2, 2), symmetric=True)
    Y = cp.Variable((2, 2))
    gamma = cp.Variable()
    xi = cp.Parameter((2, 1))
    rows = cp.Parameter((2, 2))  # rows 3 and 4 of H(theta)
    constraints = [
        psd(cp.bmat([[np.ones((1, 1)), xi.T], [xi, Q]])),
        _invariance_lmi(Q, Y, gamma, robot.sample_time, _sqrtm(params.Qx), _sqrtm(params.Qu)),
        # (23d): rows 1 and 2 are the negatives of 3 and 4 and give the same LMIs.
        *[psd(cp.bmat([[Q, (rows[i : i + 1, :] @ Y).T], [rows[i : i + 1, :] @ Y, np.ones((1, 1))]])) for i in range(2)],
        offline.Q - Q >> 0,
    ]
    problem = cp.Problem(cp.Minimize(gamma), constraints)
    assert problem.is_dpp()
    return OnlineModel(problem, Q, Y, gamma, xi, rows)


class OnlineProblem:
    """Problem (23) compiled once with cvxpy Parameters: the plain reference path (`solver = "cvxpy"`)."""

    def __init__(self, robot: RobotParams, params: RHCParams, offline: OfflineSolution):
        self.model = online_model(robot, params, offline)
        self.problem = self.model.problem
        self.Q, self.Y, self.gamma = self.model.Q, self.model.Y, self.model.gamma
        self.xi, self.rows = self.model.xi, self.model.rows

    def solve(self, xi: Array, rows: Array) -> Array | None:
        """The gain Y Q^-1, or None when the solver does not return an optimal solution."""
        self.xi.value = np.asarray(xi, dtype=float).reshape(2, 1)
        self.rows.value = rows
        try:
            self.problem.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            return None
        if self.problem.status != cp.OPTIMAL or self.Q.value is None:
            return None
        if not np.linalg.det(self.Q.value) > 0:  # Q > 0 at any solved point; never trust a singular Q
            return None
        return np.linalg.solve(self.Q.value.T, self.Y.value.T).T


# m (74 encoder pulses): below it the online problem is ill-posed (no attained optimum at xi = 0) and
# Clarabel often stops short of `Solved` (14-30 % of solves between 0.1 and 0.2 mm).
DEGENERATE_ERROR = 5e-4


class RecedingHorizonController:
    """`rhc` (online law (23)-(24)) or, with online=False, `rhc-offline` (law (21) alone)."""

    horizon = 0

    def __init__(self, robot: RobotParams, params: RHCParams, online: bool = True):
        self.robot = robot
        self.params = params
        self.online = online
        self.name = "rhc" if online else "rhc-offline"
        self.offline: OfflineSolution | None = None
        self._problem: Any = None
        self.last_solve_s = 0.0
        self.online_gain_used = False  # the last step's gain came from the online solve (else the offline one)

    def start(self, pose: Array, reference: ReferenceWindow) -> None:
        xi0 = reference.current - np.asarray(pose[:2], dtype=float)
        self.offline = solve_offline(self.robot, self.params, xi0)
        if self.online:
            self._problem = self._make_online_problem(self.offline)

    def _make_online_problem(self, offline: OfflineSolution) -> Any:
        if self.params.solver == "fast":
            from khepera_rhc.controllers.fast_lmi import FastOnlineProblem

            return FastOnlineProblem(self.robot, self.params, offline)
        return OnlineProblem(self.robot, self.params, offline)

    def gain(self, theta: float, xi: Array) -> tuple[Array, str]:
        """The gain Y Q^-1 applied at this step and the row status."""
        assert self.offline is not None, "start() must be called before step()"
        self.online_gain_used = False
        if not self.online:
            return self.offline.gain, "ok"
        if float(np.hypot(*xi)) < DEGENERATE_ERROR:
            # Problem (23) has no attained optimum at xi = 0 (Q may shrink to 0) and is at the solver's
            # tolerance just above it; the offline gain is feasible for (23), and at this error any
            # admissible command is a few speed units at most.
            return self.offline.gain, "ok"
        gain = self._problem.solve(xi, input_constraint_rows(self.robot, theta, self.params.b))
        if gain is None or not np.all(np.isfinite(gain)):
            return self.offline.gain, "fallback"
        self.online_gain_used = True
        return gain, "ok"

    def step(self, pose: Array, reference: ReferenceWindow) -> Command:
        theta = float(pose[2])
        xi = reference.current - np.asarray(pose[:2], dtype=float)
        gain, status = self.gain(theta, xi)
        assert self.offline is not None  # gain() has checked it
        ellipsoid_q = _last_solved_q(self._problem) if self.online_gain_used else self.offline.Q
        u = -gain @ xi
        v, omega = linearizing_matrix(theta, self.params.b) @ u
        if status == "fallback" or not self.online:
            # K0 respects the limit only inside E0; outside it (Assumption 1 broken) saturate.
            saturated = saturated_command(self.robot, v, omega, status)
            return dataclasses.replace(saturated, ellipsoid_q=ellipsoid_q, ellipsoid_centre=reference.current)
        demand = wheels_from_unicycle(self.robot, v, omega)
        return Command(demand, demand, status, ellipsoid_q=ellipsoid_q, ellipsoid_centre=reference.current)


def _last_solved_q(problem: Any) -> Array | None:
    """Q_k of the online problem's last solve (shown by the recorders), whichever solver path ran."""
    last_solution = getattr(problem, "last_solution", None)
    if callable(last_solution):
        solution = last_solution()
        return None if solution is None else solution[0]
    q = getattr(getattr(problem, "Q", None), "value", None)
    return None if q is None else np.array(q)


def _params(overrides: Mapping[str, Any], name: str) -> RHCParams:
    params = override(RHCParams(), overrides, f"controller.{name}")
    params.validate(f"controller.{name}")
    return params


def make_online(robot: RobotParams, overrides: Mapping[str, Any]) -> RecedingHorizonController:
    return RecedingHorizonController(robot, _params(overrides, "rhc"), online=True)


def make_offline(robot: RobotParams, overrides: Mapping[str, Any]) -> RecedingHorizonController:
    return RecedingHorizonController(robot, _params(overrides, "rhc-offline"), online=False)
