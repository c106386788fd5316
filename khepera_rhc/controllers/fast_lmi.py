"""The Clarabel path (`solver = "clarabel"`): the scaled problem (23) with cvxpy as the modelling layer and
Clarabel called directly.

cvxpy's per-call overhead (parameter propagation through the reduction chain, building the solver data,
a new Clarabel solver every call, unpacking the solution) costs more than Clarabel itself. Here it is all
paid once, at construction:

1. The problem is the one `lmi_cvxpy.online_model` defines, the same object the plain path solves.
2. cvxpy canonicalizes it once for Clarabel. The conic data (A, b) that cvxpy would hand to Clarabel is
   affine in the parameters p = (xi, rows, q0) (DPP), so it is probed at p = 0 and at the ten unit vectors,
   through `problem.get_problem_data(CLARABEL)` itself, so every cvxpy convention (the sign of A, the
   scaled upper-triangle PSD cones, the cone order) is cvxpy's own. The result is stored as one dense
   matrix per output: A.data = MA @ [1, p], b = Mb @ [1, p], over the union of the sparsity patterns.
   A random probe checks the map at construction.
3. The primal solution maps back to Q and Y linearly; that map is probed the same way, through cvxpy's
   own inverse chain (`chain.invert`), so the symmetric-variable packing is cvxpy's too.
4. Each step: A's nonzeros and b are one matrix-vector product each, written into a CSC matrix whose
   structure is fixed, and handed to `clarabel.DefaultSolver` with the settings the plain path passes
   through cvxpy (Clarabel's defaults, tolerances CLARABEL_TOLERANCE), so Clarabel solves exactly the
   problem the plain path gives it and returns the same iterates (the tests see differences of 1e-15).

Why a new solver each step rather than `solver.update(A=..., b=...)`: Clarabel allows data updates only
with chordal decomposition off, and then it solves a differently decomposed cone program. Problem (23)
minimizes gamma alone, its optimal (Q, Y) are not unique, and an interior-point method ends near the
analytic centre of the optimal face for its own barrier: with decomposition off the gain Y Q^-1 moves
by up to 4e-2 (u = -K xi by up to 8e-3 m/s) against the plain path, while gamma agrees to 1e-6. And it
is not faster: the in-place update saves the 0.1 ms setup (chordal analysis, symbolic factorization)
but the undecomposed problem's iterations cost about as much more (docs/performance.md). Presolve,
which drops rows with infinite bounds (23) does not have, is off: it changes nothing and costs setup.

Status: only Clarabel's `Solved` gives a solution, the same rule as the plain path, where cvxpy maps
`AlmostSolved` to OPTIMAL_INACCURATE and PlainOnlineProblem rejects it. Anything else returns None, and
the controller applies the offline gain, which is always feasible (Q_k <= Q0 keeps it so). A `Solved`
point is still only nearly feasible (Clarabel's tolerance): the controller certifies it (lmi23.certify)
before using it. Clarabel is an interior-point solver without warm start, so there is none.
"""

from __future__ import annotations

import time
from typing import Any  # Any: clarabel's solver and settings (untyped)

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.reductions.solution import Solution as CvxpySolution
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones

from khepera_rhc.controllers.lmi23 import Array, Instance, Solution, Weights
from khepera_rhc.controllers.lmi_cvxpy import CLARABEL_TOLERANCE, OnlineModel, online_model

N_PARAMS = 10  # xi / |xi| (2), the two scaled rows of H(theta) (4, row-major), Q0 / |xi|^2 (4, row-major)


def _set_parameters(model: OnlineModel, p: Array) -> None:
    model.xi.value = p[:2].reshape(2, 1)
    model.rows.value = p[2:6].reshape(2, 2)
    model.q0.value = p[6:].reshape(2, 2)


def _parameters(instance: Instance) -> Array:
    p = np.empty(N_PARAMS + 1)
    p[0] = 1.0
    p[1:3] = instance.xi_unit
    p[3:7] = np.ravel(instance.rows)
    p[7:] = np.ravel(instance.q0)
    return p


def _conic_data(model: OnlineModel, p: Array) -> tuple[Array, Array, Array, Any]:
    """Dense A, b, c and the cone dims that cvxpy hands to Clarabel at parameter value p."""
    _set_parameters(model, p)
    data, _, _ = model.problem.get_problem_data(cp.CLARABEL)
    if data.get("P") is not None and sp.csc_matrix(data["P"]).nnz:
        raise AssertionError("problem (23) has a linear objective; cvxpy produced a quadratic one")
    return sp.csc_matrix(data["A"]).toarray(), np.asarray(data["b"], float), np.asarray(data["c"], float), data["dims"]


def clarabel_settings(tolerance: float = CLARABEL_TOLERANCE) -> Any:
    """Clarabel's defaults, quiet, with its gap and feasibility tolerances set to `tolerance` (as the
    plain path passes them through cvxpy). Presolve only drops rows with infinite bounds, which (23) has
    none of: off, it saves its setup and changes nothing."""
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
    return settings


class FastOnlineProblem:
    """Problem (23) from `online_model`, its Clarabel data computed by precomputed affine maps and
    solved by Clarabel directly; `solve` has PlainOnlineProblem.solve's contract."""

    def __init__(self, weights: Weights, tolerance: float = CLARABEL_TOLERANCE):
        self.model = online_model(weights)
        model = self.model

        # 2. The affine map from p to (A, b), probed through cvxpy's own pipeline.
        A0, b0, c, dims = _conic_data(model, np.zeros(N_PARAMS))
        dA, db = [], []
        for i in range(N_PARAMS):
            Ai, bi, ci, _ = _conic_data(model, np.eye(N_PARAMS)[i])
            if not np.array_equal(ci, c):
                raise AssertionError("the objective of (23) must not depend on the parameters")
            dA.append(Ai - A0)
            db.append(bi - b0)
        pattern = (A0 != 0) | np.any([d != 0 for d in dA], axis=0)
        rows_idx, cols_idx = np.nonzero(pattern)
        structure = sp.csc_matrix((np.ones(rows_idx.size), (rows_idx, cols_idx)), shape=A0.shape)
        structure.sort_indices()
        csc_rows = structure.indices
        csc_cols = np.repeat(np.arange(A0.shape[1]), np.diff(structure.indptr))
        self._MA = np.column_stack([A0[csc_rows, csc_cols]] + [d[csc_rows, csc_cols] for d in dA])
        self._Mb = np.column_stack([b0] + db)
        self._indices = structure.indices.copy()
        self._indptr = structure.indptr.copy()
        self._shape = A0.shape
        self._q = c

        # A random probe checks that the data is affine in p (cvxpy's DPP promise) and the map right.
        rng = np.random.default_rng(0)
        p_check = rng.normal(size=N_PARAMS)
        A_check, b_check, _, _ = _conic_data(model, p_check)
        A_mapped = self._matrix(self._MA @ np.r_[1.0, p_check]).toarray()
        if not (
            np.allclose(A_mapped, A_check, atol=1e-12)
            and np.allclose(self._Mb @ np.r_[1.0, p_check], b_check, atol=1e-12)
        ):
            raise AssertionError("the conic data of (23) is not affine in the parameters as probed")

        # 3. x -> (Q, Y, gamma), probed through cvxpy's inverse chain.
        self._Jq, self._Jy, self._Jg = self._solution_map(A0.shape[1])

        # 4. The fixed parts of each step's Clarabel call; A's values are overwritten in place.
        to_cones: Any = dims_to_solver_cones  # untyped in cvxpy
        self._cones = to_cones(dims)
        self._settings = clarabel_settings(tolerance)
        n = A0.shape[1]
        self._P = sp.csc_matrix((n, n))
        self._A = self._matrix(self._MA[:, 0].copy())
        self._solver: Any = None
        self.last_status = ""
        self.last_iterations = 0
        self.last_solver_s = 0.0  # Clarabel's set-up and solve in the last call, s
        self._x: Array | None = None

    def last_solution(self) -> tuple[Array, Array, float] | None:
        """Q, Y and gamma of the last solve that returned a gain."""
        if self._x is None:
            return None
        return (self._Jq @ self._x).reshape(2, 2), (self._Jy @ self._x).reshape(2, 2), float(self._Jg @ self._x)

    def last_gamma(self) -> float | None:
        solution = self.last_solution()
        return None if solution is None else solution[2]

    def _matrix(self, values: Array) -> sp.csc_matrix:
        return sp.csc_matrix((values, self._indices, self._indptr), shape=self._shape)

    def _solution_map(self, n: int) -> tuple[Array, Array, Array]:
        """Jq (4 x n), Jy (4 x n), Jg (n,) with vec(Q) = Jq x, vec(Y) = Jy x (row-major), gamma = Jg x."""
        model = self.model
        _set_parameters(model, np.zeros(N_PARAMS))
        _, chain, inverse_data = model.problem.get_problem_data(cp.CLARABEL)
        Jq = np.zeros((4, n))
        Jy = np.zeros((4, n))
        Jg = np.zeros(n)
        for j in range(n + 1):
            x = np.zeros(n)
            if j < n:
                x[j] = 1.0
            # What the Clarabel interface's own invert() hands up the chain for a solved problem.
            solution = CvxpySolution(cp.OPTIMAL, 0.0, {inverse_data[-1][chain.solver.VAR_ID]: x}, {}, {})
            for reduction, inverse in reversed(list(zip(chain.reductions[:-1], inverse_data[:-1]))):
                solution = reduction.invert(solution, inverse)
            values = solution.primal_vars
            q = np.asarray(values[model.Q.id], dtype=float).reshape(4)
            y = np.asarray(values[model.Y.id], dtype=float).reshape(4)
            g = float(values[model.gamma.id])
            if j == n:
                if np.any(q) or np.any(y) or g:
                    raise AssertionError("the map from the solver's x to (Q, Y, gamma) has an offset")
            else:
                Jq[:, j], Jy[:, j], Jg[j] = q, y, g
        return Jq, Jy, Jg

    def data(self, instance: Instance) -> tuple[Array, Array]:
        """The nonzeros of A and the vector b that Clarabel solves for the instance."""
        p = _parameters(instance)
        return self._MA @ p, self._Mb @ p

    def solve(self, instance: Instance, start: Solution | None = None) -> Solution | None:
        """(Q, Y, gamma) of the scaled problem, or None when Clarabel does not return `Solved`.
        Clarabel has no warm start: `start` is not used."""
        a, b = self.data(instance)
        self._x = None
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            self.last_status = "non-finite input"
            return None
        self._A.data[:] = a
        tick = time.perf_counter()
        self._solver = clarabel.DefaultSolver(self._P, self._q, self._A, b, self._cones, self._settings)
        solution = self._solver.solve()
        self.last_solver_s = time.perf_counter() - tick
        self.last_status = str(solution.status)
        self.last_iterations = solution.iterations
        if self.last_status != "Solved":
            return None
        self._x = np.asarray(solution.x)
        found = self.last_solution()
        assert found is not None
        return Solution(*found)
