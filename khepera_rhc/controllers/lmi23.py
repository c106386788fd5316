"""Problem (23) in plain numpy: the |xi|-scaled instance, its five LMI blocks, a closed-form strictly
feasible point, and the certificate every online solution must pass before its gain is applied.

Scaling. With s = |xi| > 0, (Q, Y, gamma) -> (Q, Y, gamma) / s^2, xi -> xi / s, the rows of H times s and
Q0 -> Q0 / s^2 map (23) onto an equivalent problem (each block is a congruence or a positive multiple of
the original one) whose data stay of order one as xi -> 0. The gain Y Q^-1 is unchanged. Unscaled, the
optimum is not attained at xi = 0 and solvers stop short of it below about 0.5 mm; scaled, it is the
problem "xi on the unit circle", solved down to any error.

Feasibility. (23a) and (23e) give Q0 >= Q >= xi xi', so (23) is feasible only if xi' Q0^-1 xi <= 1, and the
offline (Q0, Y0, gamma0) is feasible whenever it is (Proposition 2): xi inside E0 is the exact test.

Certificate. A solver's (Q, Y, gamma) is accepted only if, after a tiny shrink toward the strictly feasible
point, each block passes a Cholesky factorization with a small margin relative to its size. Then
|h_i Y Q^-1 xi| <= 1 for every row, i.e. the wheel limit holds for the applied command, as a checked fact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

BLOCK_SIZES = (3, 8, 3, 3, 2)  # (23a), (23c), (23d) for rows 3 and 4 of H(theta), (23e)
# Relative margin of the Cholesky test: a block B passes if B - MARGIN * max|diag B| I is positive definite.
CERTIFICATE_MARGIN = 1e-12
# Shrinks toward the strictly feasible point tried in turn; the first that passes is applied. 0 first: an
# interior-point iterate is strictly feasible as it is, but at the optimum some blocks are singular to
# rounding, and a solver's point may be outside by its tolerance. Each step moves gamma by the fraction
# times (gamma of the interior point - gamma), so the ladder stops at 1e-7.
CERTIFICATE_SHRINKS = (0.0, 1e-10, 1e-9, 1e-8, 1e-7)


@dataclass(frozen=True)
class Weights:
    """What (23c) needs from the robot and the tuning: A = I2, B = Ts I2, Qx^1/2, Qu^1/2."""

    sample_time: float
    sqrt_qx: Array
    sqrt_qu: Array


@dataclass(frozen=True)
class Instance:
    """Problem (23) at one step, scaled by s = |xi|: xi_unit = xi / s, rows = s H(theta)[2:4],
    q0 = Q0 / s^2."""

    scale: float
    xi_unit: Array
    rows: Array
    q0: Array

    @property
    def e0_level(self) -> float:
        """xi' Q0^-1 xi (scale-free): (23) is feasible if and only if it is at most 1."""
        return float(self.xi_unit @ np.linalg.solve(self.q0, self.xi_unit))


@dataclass(frozen=True)
class Solution:
    """(Q, Y, gamma) of the scaled problem; the gain Y Q^-1 is that of the original one."""

    Q: Array
    Y: Array
    gamma: float

    @property
    def gain(self) -> Array:
        return np.linalg.solve(self.Q.T, self.Y.T).T

    def toward(self, other: Solution, fraction: float) -> Solution:
        """(1 - fraction) self + fraction other."""
        if fraction == 0.0:
            return self
        keep = 1.0 - fraction
        return Solution(
            keep * self.Q + fraction * other.Q,
            keep * self.Y + fraction * other.Y,
            keep * self.gamma + fraction * other.gamma,
        )


def scaled_instance(xi: Array, rows: Array, q0: Array) -> Instance:
    """The scaled instance of (23) for error xi (m), rows 3 and 4 of H(theta), offline Q0; xi must be nonzero."""
    xi = np.asarray(xi, dtype=float).reshape(2)
    scale = float(math.hypot(xi[0], xi[1]))
    if not scale > 0:
        raise ValueError("the scaled problem needs xi != 0")
    return Instance(scale, xi / scale, np.asarray(rows, dtype=float) * scale, np.asarray(q0, dtype=float) / scale**2)


def lmi_blocks(instance: Instance, weights: Weights, solution: Solution) -> list[Array]:
    """The five matrices that (23) requires positive semidefinite, written out from the paper."""
    Q, Y, gamma = solution.Q, solution.Y, solution.gamma
    xi = instance.xi_unit
    a = np.empty((3, 3))
    a[0, 0] = 1.0
    a[0, 1:] = xi
    a[1:, 0] = xi
    a[1:, 1:] = Q
    c = np.zeros((8, 8))
    closed = Q + weights.sample_time * Y  # A Q + B Y
    state = weights.sqrt_qx @ Q
    control = weights.sqrt_qu @ Y
    c[0:2, 0:2] = Q
    c[2:4, 0:2] = closed
    c[0:2, 2:4] = closed.T
    c[2:4, 2:4] = Q
    c[4:6, 0:2] = state
    c[0:2, 4:6] = state.T
    c[6:8, 0:2] = control
    c[0:2, 6:8] = control.T
    c[4:6, 4:6] = gamma * np.eye(2)
    c[6:8, 6:8] = gamma * np.eye(2)
    blocks = [a, c]
    for h in instance.rows:
        d = np.empty((3, 3))
        hy = h @ Y
        d[0:2, 0:2] = Q
        d[2, 0:2] = hy
        d[0:2, 2] = hy
        d[2, 2] = 1.0
        blocks.append(d)
    blocks.append(instance.q0 - Q)
    return blocks


def _largest_eigenvalue_of_product(A: Array, B: Array) -> float:
    """lambda_max(A B) for symmetric positive definite 2x2 A, B (real eigenvalues), in closed form."""
    p = A @ B
    half_trace = 0.5 * float(p[0, 0] + p[1, 1])
    det = float(p[0, 0] * p[1, 1] - p[0, 1] * p[1, 0])
    return half_trace + math.sqrt(max(half_trace * half_trace - det, 0.0))


def strictly_feasible_point(instance: Instance, weights: Weights) -> Solution | None:
    """A point strictly inside every block of (23), in closed form, or None when xi is not inside E0.

    Q = t Q0 with xi' Q0^-1 xi < t < 1 for (23a) and (23e); Y = -k Q, so A Q + B Y = (1 - k Ts) Q and
    (23d) reads k^2 t h Q0 h' < 1. For such (Q, Y), (23c) holds exactly when gamma exceeds
    lambda_max(Q (Qx + k^2 Qu)) / (1 - (1 - k Ts)^2) (its Schur complement); k is the best of a few
    values that keep (23d) strict, gamma 1.5 times that bound."""
    level = instance.e0_level
    if not level < 1.0:
        return None
    t = min(2.0 * level, 0.5 * (1.0 + level))
    Q = t * instance.q0
    spread = max(float(h @ Q @ h) for h in instance.rows)
    ts = weights.sample_time
    k_limit = 0.9 / math.sqrt(spread) if spread > 0 else math.inf
    qx = weights.sqrt_qx @ weights.sqrt_qx
    qu = weights.sqrt_qu @ weights.sqrt_qu
    best_gamma, best_k = math.inf, 0.0
    for fraction in (0.25, 0.5, 0.75, 1.0, 1.25):
        k = min(fraction / ts, k_limit)
        contraction = 1.0 - (1.0 - k * ts) ** 2
        gamma = _largest_eigenvalue_of_product(Q, qx + k * k * qu) / contraction
        if gamma < best_gamma:
            best_gamma, best_k = gamma, k
    return Solution(Q, -best_k * Q, 1.5 * best_gamma)


def _blocks_pass(blocks: list[Array]) -> bool:
    """Every block positive definite with the relative margin, by one Cholesky of their block diagonal."""
    total = sum(block.shape[0] for block in blocks)
    diagonal = np.zeros((total, total))
    at = 0
    for block in blocks:
        m = block.shape[0]
        if not np.all(np.isfinite(block)):
            return False
        size = float(np.max(np.abs(np.diag(block))))
        diagonal[at : at + m, at : at + m] = block - CERTIFICATE_MARGIN * size * np.eye(m)
        at += m
    try:
        np.linalg.cholesky(diagonal)
    except np.linalg.LinAlgError:
        return False
    return True


def certify(instance: Instance, weights: Weights, candidate: Solution, interior: Solution) -> Solution | None:
    """The candidate, shrunk as little as the ladder allows toward `interior`, if it passes (23a), (23c),
    (23d) and (23e) with the margin; otherwise None (the controller then applies the offline gain)."""
    for fraction in CERTIFICATE_SHRINKS:
        point = candidate.toward(interior, fraction)
        if _blocks_pass(lmi_blocks(instance, weights, point)):
            return point
    return None
