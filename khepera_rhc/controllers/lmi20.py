"""Problem (20) of Proposition 1, the offline stage, written out in numpy and handed to Clarabel directly.

Why not cvxpy: importing it costs about 1.2 s, more than everything else a run loads at start-up, and the
offline stage was its only use on the default path (`solver = "ipm"`). The problem is small enough to
write as conic data by hand: eight variables x = (q11, q12, q22, y11, y12, y21, y22, gamma) (as
lmi23.pack) and four blocks affine in x, each in one of Clarabel's PSD triangle cones.
`lmi_cvxpy.solve_offline` is the same problem written in cvxpy: the `solver = "cvxpy"` reference path
uses it, and the tests compare the two by gamma and by the blocks' eigenvalues, never by (Q, Y)
(minimizing gamma alone leaves them not unique).

Certificate. Minimizing gamma alone leaves a wide optimal face: on 20 of 338 starts (a 13 x 13 grid of
xi(0) over +-0.9 m, both presets) Clarabel stops at `AlmostSolved` (cvxpy's optimal_inaccurate, which
used to refuse the run) with blocks up to 2e-7 (relative) outside; a `Solved` point is outside by up to
1e-8. Either is accepted only if, shrunk as little as the ladder allows toward a strictly feasible point
in closed form, every block passes a Cholesky factorization with lmi23's margin: (Q0, Y0) is then inside
(20) as a checked fact, and so feasible for (23) at every step whose xi lies in E0 (Proposition 2).
"""

from __future__ import annotations

import math
from typing import Any  # Any: clarabel's settings (untyped)

import numpy as np

from khepera_rhc.controllers.lmi23 import (
    Array,
    Solution,
    Weights,
    containment_block,
    invariance_block,
    positive_with_margin,
    unpack,
)
from khepera_rhc.errors import UsageError

N_VARIABLES = 8
GAMMA = 7  # the index of gamma in x: the objective
SQRT2 = math.sqrt(2.0)
# Clarabel's names for the outcomes, in the words cvxpy uses (the error message stays the same).
STATUS_WORDS = {"PrimalInfeasible": "infeasible", "DualInfeasible": "unbounded"}
ACCEPTED = ("Solved", "AlmostSolved")  # then certified
UNCERTIFIED = "solved outside its constraints"  # a point the certificate refused
# Shrinks toward the strictly feasible point tried in turn (as lmi23.CERTIFICATE_SHRINKS, longer: an
# AlmostSolved point may be further out). Each moves gamma by the fraction times (its gap to the point's).
SHRINKS = (0.0, 1e-10, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)


def offline_blocks(
    weights: Weights, ball_radius: float, vision_radius: float, xi0: Array, solution: Solution
) -> list[Array]:
    """The four matrices that (20) requires positive semidefinite, written out from the paper:
    (20a) xi(0) in E0, (20c) invariance and cost, (20d) the input ball of radius r_u, (20e) d_r."""
    Q, Y = solution.Q, solution.Y
    ball = np.empty((4, 4))
    ball[0:2, 0:2] = ball_radius**2 * np.eye(2)
    ball[0:2, 2:4] = Y
    ball[2:4, 0:2] = Y.T
    ball[2:4, 2:4] = Q
    return [
        containment_block(np.asarray(xi0, dtype=float).reshape(2), Q),
        invariance_block(weights, solution),
        ball,
        Q - vision_radius**2 * np.eye(2),
    ]


def strictly_feasible_point(weights: Weights, ball_radius: float, vision_radius: float, xi0: Array) -> Solution:
    """A point strictly inside the four blocks of (20), in closed form.

    Q = c I with c above both |xi(0)|^2 and d_r^2: (20a) and (20e). Y = -k Q with k below r_u / sqrt(c):
    (20d) reads k^2 c < r_u^2. Then A Q + B Y = (1 - k Ts) Q and (20c) holds when gamma exceeds
    c lambda_max(Qx + k^2 Qu) / (1 - (1 - k Ts)^2) (its Schur complement); gamma is twice that."""
    xi = np.asarray(xi0, dtype=float).reshape(2)
    c = 1.5 * max(vision_radius**2, float(xi @ xi))
    ts = weights.sample_time
    k = min(1.0 / ts, 0.5 * ball_radius / math.sqrt(c))
    largest = float(np.linalg.eigvalsh(weights.qx + k * k * weights.qu)[-1])
    gamma = 2.0 * c * largest / (1.0 - (1.0 - k * ts) ** 2)
    return Solution(c * np.eye(2), -k * c * np.eye(2), gamma)


def blocks_pass(blocks: list[Array]) -> bool:
    """Each block passes the certificate's test of (23): a Cholesky factorization of
    B - margin max|diag B| I (lmi23.positive_with_margin)."""
    return all(positive_with_margin(block) for block in blocks)


def certify(
    weights: Weights, ball_radius: float, vision_radius: float, xi0: Array, candidate: Solution
) -> tuple[Solution, float] | None:
    """The candidate shrunk by the first fraction of SHRINKS whose point passes every block, and that
    fraction; None if none does."""
    interior = strictly_feasible_point(weights, ball_radius, vision_radius, xi0)
    for fraction in SHRINKS:
        point = candidate.toward(interior, fraction)
        if blocks_pass(offline_blocks(weights, ball_radius, vision_radius, xi0, point)):
            return point, fraction
    return None


def svec(matrix: Array) -> Array:
    """Clarabel's PSD triangle packing: the upper triangle column by column, off-diagonals times sqrt 2."""
    rows, cols = np.triu_indices(matrix.shape[0])
    order = np.lexsort((rows, cols))  # column-major
    rows, cols = rows[order], cols[order]
    return np.where(rows == cols, 1.0, SQRT2) * matrix[rows, cols]


def conic_data(
    weights: Weights, ball_radius: float, vision_radius: float, xi0: Array
) -> tuple[Array, Array, list[int]]:
    """(A, b, block sizes) with s = b - A x = the packed blocks at x: the blocks are affine in x, so
    b is them at x = 0 and column i of A is minus their change along x_i."""

    def packed(x: Array) -> tuple[Array, list[int]]:
        blocks = offline_blocks(weights, ball_radius, vision_radius, xi0, unpack(x))
        return np.concatenate([svec(block) for block in blocks]), [block.shape[0] for block in blocks]

    b, sizes = packed(np.zeros(N_VARIABLES))
    A = np.column_stack([b - packed(unit)[0] for unit in np.eye(N_VARIABLES)])
    return A, b, sizes


def solve_offline(weights: Weights, ball_radius: float, vision_radius: float, xi0: Array) -> Solution:
    """Problem (20) of Proposition 1 for the input ball of radius r_u and vision radius d_r: Clarabel with
    its default settings (those cvxpy passes), quiet; its point, certified."""
    import clarabel  # when (20) is solved, not when this module is imported: with SciPy, 0.2 s
    import scipy.sparse as sp

    A, b, sizes = conic_data(weights, ball_radius, vision_radius, xi0)
    q = np.zeros(N_VARIABLES)
    q[GAMMA] = 1.0
    settings: Any = clarabel.DefaultSettings()
    settings.verbose = False
    cones = [clarabel.PSDTriangleConeT(size) for size in sizes]
    solver = clarabel.DefaultSolver(sp.csc_matrix((N_VARIABLES, N_VARIABLES)), q, sp.csc_matrix(A), b, cones, settings)
    result = solver.solve()
    status = str(result.status)
    certified = None
    if status in ACCEPTED:
        certified = certify(weights, ball_radius, vision_radius, xi0, unpack(np.asarray(result.x, dtype=float)))
    if certified is None:
        raise refused(STATUS_WORDS.get(status, status) if status not in ACCEPTED else UNCERTIFIED, xi0, vision_radius)
    return certified[0]


def refused(outcome: str, xi0: Array, vision_radius: float) -> UsageError:
    """The one error of the offline stage, on either path: the run does not start."""
    return UsageError(
        f"the offline RHC problem (20) is {outcome} for |xi(0)| = {np.linalg.norm(xi0):.3f} m, "
        f"d_r = {vision_radius} m: start closer to r(0) or change the weights"
    )
