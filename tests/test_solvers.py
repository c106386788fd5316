"""Every online solve path for (23) held to one standard (issue 13).

The optimum of (23) is a face, not a point (it minimizes gamma alone), so solvers are compared by
objective and certified feasibility, never by the returned (Q, Y):

- a solution a path returns is certified (lmi23.certify), and the certified point's blocks, written out
  independently from the paper (lmi23.lmi_blocks), have positive eigenvalues (for the Clarabel paths,
  within 1 % of the boundary of E0 a solution may fail the certificate: the step then falls back);
- its gamma is within 1e-6 (relative) of Clarabel at tolerance 1e-10 on the same scaled problem (1e-9,
  then 1e-8, where Clarabel stops short of `Solved` at 1e-10);
- the structured solver (`ipm`) returns one for every instance inside E0;
- instances outside E0 (where (23) is infeasible) are detected, by every path.

Instances: hypothesis (orientation, direction, |xi| log-uniform from 1e-4 of E0 to its boundary) and the
states captured along the paper's eight and circle in both experiments (tests/data/rhc_states.csv,
written by benchmarks/capture_states.py). benchmarks/solver_sweep.py runs the same checks on thousands.
"""

from __future__ import annotations

import csv
import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khepera_rhc.controllers import lmi23
from khepera_rhc.controllers.base import unicycle_matrix
from khepera_rhc.controllers.fast_lmi import FastOnlineProblem
from khepera_rhc.controllers.rhc import (
    SOLVERS,
    RHCParams,
    input_constraint_rows,
    online_solver,
    solve_offline,
    weights,
)
from khepera_rhc.params import PRESETS

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate")

GAMMA_TOL = 1e-6
COMPARED: dict[str, int] = {}  # accepted solutions whose gamma was compared with the reference, per path
STATES = Path(__file__).parent / "data" / "rhc_states.csv"
PARAMS = RHCParams()


@cache
def setup(robot_name: str, xi0: tuple[float, float] = (-0.6, 0.0)):
    robot = PRESETS[robot_name]
    problem_weights = weights(robot, PARAMS)
    offline = solve_offline(robot, PARAMS, np.array(xi0))
    references = tuple(FastOnlineProblem(problem_weights, tolerance=t) for t in (1e-10, 1e-9, 1e-8))
    return robot, problem_weights, offline, references


def reference_solution(references, instance, interior):
    """Clarabel at tolerance 1e-10; on the few instances where it stops short of `Solved` there (about
    1 in 150), at 1e-9, then at 1e-8 (its default)."""
    for reference in references:
        found = reference.solve(instance, interior)
        if found is not None:
            return found
    return None


@cache
def solver(name: str, robot_name: str):
    return online_solver(name, setup(robot_name)[1])


def e0_point(offline, angle: float, fraction: float) -> np.ndarray:
    values, vectors = np.linalg.eigh(offline.Q)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    return root @ (fraction * np.array([math.cos(angle), math.sin(angle)]))


def held_to_the_standard(name: str, robot_name: str, theta: float, xi: np.ndarray, xi0=(-0.6, 0.0)):
    """Solve with path `name` and check the standard; returns the accepted solution (or None)."""
    robot, problem_weights, offline, references = setup(robot_name, xi0)
    instance = lmi23.scaled_instance(xi, input_constraint_rows(robot, theta, PARAMS.b), offline.Q)
    interior = lmi23.strictly_feasible_point(instance, problem_weights)
    assert interior is not None, "xi inside E0 must give a strictly feasible start"
    assert lmi23.blocks_pass(instance, problem_weights, interior)
    candidate = solver(name, robot_name).solve(instance, interior)
    if name == "ipm":
        assert candidate is not None, (theta, xi, solver(name, robot_name).last_status)
    if candidate is None:
        return None  # not solved: the controller applies the offline gain (status fallback)
    accepted = lmi23.certify(instance, problem_weights, candidate, interior)
    if accepted is None and name != "ipm" and instance.e0_level > 0.99:
        # Clarabel's points lie outside by up to its tolerance; where the feasible set is thin (near the
        # boundary of E0) the ladder's shrinks cannot always bring them in: 1 of 2905 in the sweep.
        # The controller applies the offline gain there (status fallback).
        return None
    assert accepted is not None, ("a returned solution failed the certificate", name, theta, xi)
    for block in lmi23.lmi_blocks(instance, problem_weights, accepted):
        assert np.linalg.eigvalsh(block)[0] > 0
    # The wheel limit as a consequence: |h Y Q^-1 xi| <= 1 for each row (xi scaled, so xi = xi / |xi|).
    assert np.max(np.abs(instance.rows @ accepted.gain @ instance.xi_unit)) <= 1 + 1e-12
    best = reference_solution(references, instance, interior)
    # Only the reference's gamma is used (its point need not pass the certificate). Where Clarabel stops
    # short of `Solved` even at 1e-8 (5 of 2910 instances in benchmarks/solver_sweep.py) there is
    # nothing to compare with.
    if best is not None:
        assert accepted.gamma == pytest.approx(best.gamma, rel=GAMMA_TOL), (name, theta, xi)
        COMPARED[name] = COMPARED.get(name, 0) + 1
    return accepted


@pytest.mark.parametrize("robot_name", ["khepera4", "paper"])
@pytest.mark.parametrize("name", SOLVERS)
@settings(max_examples=20, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    angle=st.floats(0, 2 * math.pi),
    log_fraction=st.floats(-4.0, math.log10(0.999)),
)
def test_random_states_inside_e0(name, robot_name, theta, angle, log_fraction):
    offline = setup(robot_name)[2]
    held_to_the_standard(name, robot_name, theta, e0_point(offline, angle, 10.0**log_fraction))


def captured_states(step: int) -> list[tuple[str, int, float, np.ndarray, tuple[float, float]]]:
    with STATES.open(newline="") as source:
        rows = list(csv.DictReader(source))
    starts = {
        (row["trajectory"], row["experiment"]): (float(row["xi_x"]), float(row["xi_y"]))
        for row in rows
        if row["k"] == "0"
    }
    picked = []
    for row in rows[1::step]:
        key = (row["trajectory"], row["experiment"])
        xi = np.array([float(row["xi_x"]), float(row["xi_y"])])
        if np.hypot(*xi) > 0:
            picked.append((row["trajectory"], int(row["experiment"]), float(row["theta"]), xi, starts[key]))
    return picked


@pytest.mark.parametrize("name", SOLVERS)
def test_states_of_the_papers_runs(name):
    states = captured_states(step=9 if name == "ipm" else 23)
    assert len(states) >= 35
    before = COMPARED.get(name, 0)
    accepted = [held_to_the_standard(name, "paper", theta, xi, xi0) for _t, _e, theta, xi, xi0 in states]
    if name == "ipm":
        assert all(solution is not None for solution in accepted)
    assert COMPARED.get(name, 0) - before >= 0.9 * len(states)  # the gamma check is not vacuous


@pytest.mark.parametrize("name", SOLVERS)
def test_outside_e0_is_detected(name):
    robot, problem_weights, offline, _ = setup("khepera4")
    for angle, fraction in [(0.3, 1.5), (-2.0, 3.0), (2.9, 1.0001), (1.0, 1.000001)]:
        xi = e0_point(offline, angle, fraction)
        instance = lmi23.scaled_instance(xi, input_constraint_rows(robot, 0.7, PARAMS.b), offline.Q)
        assert lmi23.strictly_feasible_point(instance, problem_weights) is None
        if fraction >= 1.0001:
            # The solvers themselves, handed the instance with the offline point as a (not strictly)
            # feasible guess, must not claim a certified optimum.
            start = lmi23.Solution(offline.Q / instance.scale**2, offline.Y / instance.scale**2, offline.gamma)
            found = solver(name, "khepera4").solve(instance, start)
            assert found is None or lmi23.certify(instance, problem_weights, found, start) is None


def test_the_certificate_rejects_what_is_outside():
    """A point just outside one block fails; its shrink toward the interior point passes only if tiny."""
    robot, problem_weights, offline, references = setup("khepera4")
    xi = e0_point(offline, 0.4, 0.3)
    instance = lmi23.scaled_instance(xi, input_constraint_rows(robot, 0.2, PARAMS.b), offline.Q)
    interior = lmi23.strictly_feasible_point(instance, problem_weights)
    best = reference_solution(references, instance, interior)
    assert best is not None and interior is not None
    # gamma lowered by 1 %: (23c) is violated by far more than the ladder's largest shrink can repair.
    lowered = lmi23.Solution(best.Q, best.Y, best.gamma * 0.99)
    assert np.linalg.eigvalsh(lmi23.lmi_blocks(instance, problem_weights, lowered)[1])[0] < 0
    assert lmi23.certify(instance, problem_weights, lowered, interior) is None
    # Q pushed past Q0 / |xi|^2 breaks (23e).
    past = lmi23.Solution(instance.q0 * 1.01, best.Y, best.gamma * 10)
    assert lmi23.certify(instance, problem_weights, past, interior) is None
    # A point that violates nothing but a margin smaller than rounding is repaired by a tiny shrink.
    accepted = lmi23.certify(instance, problem_weights, best, interior)
    assert accepted is not None and accepted.gamma == pytest.approx(best.gamma, rel=1e-6)


def test_the_scaled_problem_has_the_gain_of_the_unscaled_one():
    """(Q, Y, gamma) / s^2 with xi / s, s H and Q0 / s^2: the gain Y Q^-1 and feasibility are unchanged."""
    robot, problem_weights, offline, references = setup("paper")
    xi = e0_point(offline, 1.1, 0.2)
    rows = input_constraint_rows(robot, -0.4, PARAMS.b)
    instance = lmi23.scaled_instance(xi, rows, offline.Q)
    interior = lmi23.strictly_feasible_point(instance, problem_weights)
    best = reference_solution(references, instance, interior)
    assert best is not None
    s = instance.scale
    unscaled = lmi23.Instance(1.0, xi, rows, offline.Q)  # the original problem, written as an instance
    original = lmi23.Solution(best.Q * s**2, best.Y * s**2, best.gamma * s**2)
    for scaled_block, block in zip(
        lmi23.lmi_blocks(instance, problem_weights, best), lmi23.lmi_blocks(unscaled, problem_weights, original)
    ):
        assert (np.linalg.eigvalsh(scaled_block)[0] >= -1e-9) == (np.linalg.eigvalsh(block)[0] >= -1e-9 * s**2)
    np.testing.assert_allclose(original.gain, best.gain, rtol=1e-12, atol=1e-12)


def fused_step(robot_name: str, theta: float, xi: np.ndarray):
    """The controller's ipm path: instance, start, solve, certificate and gain in one compiled call."""
    robot, _, offline, _ = setup(robot_name)
    ipm_solver = solver("ipm", robot_name)
    wheel_rows = np.linalg.inv(unicycle_matrix(robot)) / robot.max_wheel_rad_s
    return ipm_solver.certified_step(theta, xi, wheel_rows, PARAMS.b, offline.Q)


@pytest.mark.parametrize("robot_name", ["khepera4", "paper"])
@settings(max_examples=30, deadline=None)
@given(
    theta=st.floats(-math.pi, math.pi),
    angle=st.floats(0, 2 * math.pi),
    log_fraction=st.floats(-4.0, math.log10(0.999)),
)
def test_the_fused_ipm_step_is_held_to_the_standard(robot_name, theta, angle, log_fraction):
    """certified_step's solution passes the certificate's blocks as it is, its gamma matches the reference,
    its gain is its own Y Q^-1, and its rows of H(theta) are the controller's."""
    robot, problem_weights, offline, references = setup(robot_name)
    xi = e0_point(offline, angle, 10.0**log_fraction)
    solution, gain, candidate = fused_step(robot_name, theta, xi)
    assert candidate and solution is not None and gain is not None
    instance = lmi23.scaled_instance(xi, input_constraint_rows(robot, theta, PARAMS.b), offline.Q)
    assert lmi23.blocks_pass(instance, problem_weights, solution)
    for block in lmi23.lmi_blocks(instance, problem_weights, solution):
        assert np.linalg.eigvalsh(block)[0] > 0
    np.testing.assert_allclose(gain, solution.gain, rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(instance.rows @ gain @ instance.xi_unit)) <= 1 + 1e-12
    interior = lmi23.strictly_feasible_point(instance, problem_weights)
    best = reference_solution(references, instance, interior)
    if best is not None:
        assert solution.gamma == pytest.approx(best.gamma, rel=GAMMA_TOL)


def test_the_fused_ipm_step_detects_outside_e0():
    offline = setup("khepera4")[2]
    for angle, fraction in [(0.3, 1.5), (2.9, 1.0001)]:
        assert fused_step("khepera4", 0.7, e0_point(offline, angle, fraction)) == (None, None, False)


@settings(max_examples=300, deadline=None)
@given(
    size=st.sampled_from([2, 3, 8]),
    seed=st.integers(0, 2**32 - 1),
    log_scale=st.floats(-3.0, 3.0),
    shift=st.floats(-2.0, 2.0),
)
def test_step_lengths_smallest_eigenvalue_from_below(size, seed, log_scale, shift):
    """ipm's step lengths rest on max(lambda_min, floor) found from below (a step never crosses the
    boundary) to 1e-4 relative."""
    from khepera_rhc.controllers import ipm

    rng = np.random.default_rng(seed)
    X = rng.standard_normal((size, size)) * 10.0**log_scale
    A = X + X.T
    A += shift * np.abs(np.linalg.eigvalsh(A)).max() * np.eye(size)
    padded = np.zeros((8, 8))
    padded[:size, :size] = A
    found = ipm._min_eigenvalue(padded, size, np.zeros(8), np.zeros(8), -ipm.STEP_FLOOR)
    smallest = np.linalg.eigvalsh(A)[0]
    scale = np.abs(A).max()
    if smallest < -ipm.STEP_FLOOR:
        assert found <= smallest + 1e-12 * scale
        assert found >= smallest * (1 + 2 * ipm.EIGEN_RELATIVE) - 1e-12 * scale
    else:
        assert -ipm.STEP_FLOOR <= found <= smallest + 1e-12 * scale
