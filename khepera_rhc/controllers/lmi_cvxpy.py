"""Problems (20) and (23) written in cvxpy: the offline solve, and the one definition of the scaled online
problem that both cvxpy-based paths use (`solver = "cvxpy"` here, `"clarabel"` in fast_lmi.py)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any  # Any: cvxpy expressions (cvxpy is untyped)

import cvxpy as cp
import numpy as np
from cvxpy.atoms.affine.bmat import bmat as untyped_bmat

from khepera_rhc.controllers.lmi20 import UNCERTIFIED, refused
from khepera_rhc.controllers.lmi20 import certify as certify_offline
from khepera_rhc.controllers.lmi23 import Array, Instance, Solution, Weights

bmat: Any = untyped_bmat  # cvxpy's bmat is untyped

# Clarabel's gap and feasibility tolerances on the online problem. Its defaults (1e-8) return points that
# fail the certificate on about 8 % of random instances (up to about 1e-8 outside a block); at 1e-9, 2904
# of its 2905 solutions pass (benchmarks/solver_sweep.py, docs/performance.md).
CLARABEL_TOLERANCE = 1e-9
CLARABEL_OPTIONS = {
    "tol_gap_abs": CLARABEL_TOLERANCE,
    "tol_gap_rel": CLARABEL_TOLERANCE,
    "tol_feas": CLARABEL_TOLERANCE,
}


def solve(problem: cp.Problem, **options: Any) -> None:
    """problem.solve with Clarabel (cvxpy's solve is untyped)."""
    untyped: Any = problem
    untyped.solve(solver=cp.CLARABEL, **options)


def psd(block: Any) -> Any:
    """A PSD constraint on an expression symmetric by construction (cvxpy wants it explicit)."""
    return (block + block.T) / 2 >> 0


def invariance_lmi(Q: Any, Y: Any, gamma: Any, weights: Weights) -> Any:
    """(20c)/(23c) with A = I2, B = Ts I2."""
    z = np.zeros((2, 2))
    closed = Q + weights.sample_time * Y
    sqrt_qx, sqrt_qu = weights.sqrt_qx, weights.sqrt_qu
    return psd(
        bmat(
            [
                [Q, closed.T, (sqrt_qx @ Q).T, (sqrt_qu @ Y).T],
                [closed, Q, z, z],
                [sqrt_qx @ Q, z, gamma * np.eye(2), z],
                [sqrt_qu @ Y, z, z, gamma * np.eye(2)],
            ]
        )
    )


def solve_offline(weights: Weights, ball_radius: float, vision_radius: float, xi0: Array) -> Solution:
    """Problem (20) of Proposition 1 for the input ball of radius r_u and vision radius d_r."""
    Q = cp.Variable((2, 2), symmetric=True)
    Y = cp.Variable((2, 2))
    gamma = cp.Variable()
    xi = np.asarray(xi0, dtype=float).reshape(2, 1)
    constraints = [
        psd(bmat([[np.ones((1, 1)), xi.T], [xi, Q]])),
        invariance_lmi(Q, Y, gamma, weights),
        psd(bmat([[ball_radius**2 * np.eye(2), Y], [Y.T, Q]])),
        Q - vision_radius**2 * np.eye(2) >> 0,
    ]
    problem = cp.Problem(cp.Minimize(gamma), constraints)
    try:
        with warnings.catch_warnings():  # "Solution may be inaccurate": the certificate below judges it
            warnings.simplefilter("ignore", UserWarning)
            solve(problem)
    except cp.SolverError:
        pass  # reported below with the problem's status
    certified = None
    if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and Q.value is not None and Y.value is not None:
        candidate = Solution(
            np.array(Q.value, dtype=np.float64), np.array(Y.value, dtype=np.float64), float(np.asarray(gamma.value))
        )
        certified = certify_offline(weights, ball_radius, vision_radius, xi0, candidate)  # as lmi20 does
    if certified is None:
        outcome = problem.status or "not solved (the solver failed)"
        if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            outcome = UNCERTIFIED
        raise refused(outcome, xi, vision_radius)
    return certified[0]


@dataclass(frozen=True)
class OnlineModel:
    """The scaled problem (23) as one cvxpy problem with Parameters `xi` (xi / |xi|, 2x1), `rows`
    (|xi| times rows 3 and 4 of H(theta)) and `q0` (Q0 / |xi|^2; symmetrized in the constraint)."""

    problem: cp.Problem
    Q: cp.Variable
    Y: cp.Variable
    gamma: cp.Variable
    xi: cp.Parameter
    rows: cp.Parameter
    q0: cp.Parameter

    def set(self, instance: Instance) -> None:
        self.xi.value = instance.xi_unit.reshape(2, 1)
        self.rows.value = instance.rows
        self.q0.value = instance.q0

    def solution(self) -> Solution | None:
        if self.Q.value is None or self.Y.value is None or self.gamma.value is None:
            return None
        return Solution(
            np.array(self.Q.value, dtype=np.float64),
            np.array(self.Y.value, dtype=np.float64),
            float(np.asarray(self.gamma.value)),
        )


def online_model(weights: Weights) -> OnlineModel:
    """Problem (23), scaled: minimize gamma s.t. (23a), (23c), (23d) for rows 3 and 4 of H(theta), (23e)."""
    Q = cp.Variable((2, 2), symmetric=True)
    Y = cp.Variable((2, 2))
    gamma = cp.Variable()
    xi = cp.Parameter((2, 1))
    rows = cp.Parameter((2, 2))
    q0 = cp.Parameter((2, 2))
    constraints = [
        psd(bmat([[np.ones((1, 1)), xi.T], [xi, Q]])),
        invariance_lmi(Q, Y, gamma, weights),
        # (23d): rows 1 and 2 are the negatives of 3 and 4 and give the same LMIs.
        *[psd(bmat([[Q, (rows[i : i + 1, :] @ Y).T], [rows[i : i + 1, :] @ Y, np.ones((1, 1))]])) for i in range(2)],
        psd(q0 - Q),
    ]
    problem = cp.Problem(cp.Minimize(gamma), constraints)
    assert problem.is_dpp()
    return OnlineModel(problem, Q, Y, gamma, xi, rows, q0)


class PlainOnlineProblem:
    """The plain reference path (`solver = "cvxpy"`): the model compiled once, `problem.solve()` each step."""

    def __init__(self, weights: Weights):
        self.model = online_model(weights)
        self.last_status = ""
        self.last_iterations = 0

    def solve(self, instance: Instance, start: Solution) -> Solution | None:
        """The optimal (Q, Y, gamma) of the scaled problem, or None when the solver does not say optimal."""
        self.model.set(instance)
        try:
            solve(self.model.problem, **CLARABEL_OPTIONS)
        except cp.SolverError:
            self.last_status = "solver error"
            return None
        self.last_status = str(self.model.problem.status)
        if self.model.problem.status != cp.OPTIMAL:
            return None
        return self.model.solution()
