"""Properties of the paper's law: Propositions 1 and 2 checked numerically."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khepera_rhc.controllers import lmi20, lmi23, lmi_cvxpy
from khepera_rhc.controllers.base import unicycle_matrix
from khepera_rhc.controllers.rhc import (
    SOLVERS,
    RecedingHorizonController,
    RHCParams,
    input_ball_radius,
    input_constraint_rows,
    linearizing_matrix,
    solve_offline,
    weights,
)
from khepera_rhc.params import PRESETS
from khepera_rhc.reference import ReferenceSource
from khepera_rhc.trajectories import EIGHT

ROBOT = PRESETS["paper"]
PARAMS = RHCParams()
OFFLINE = solve_offline(ROBOT, PARAMS, np.array([-0.6, 0.0]))
TOL = 1e-5  # relative slack for the solver's feasibility tolerance


def wheels_for(gain, theta, xi):
    u = -gain @ xi
    v, omega = linearizing_matrix(theta, PARAMS.b) @ u
    return np.linalg.solve(unicycle_matrix(ROBOT), [v, omega])


def point_in_e0(direction_angle, radius_fraction):
    """A point of E0 = {xi : xi' Q0^-1 xi <= 1}: Q0^(1/2) times a point of the unit disc."""
    values, vectors = np.linalg.eigh(OFFLINE.Q)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    return root @ (radius_fraction * np.array([math.cos(direction_angle), math.sin(direction_angle)]))


def online_controller(solver="ipm"):
    controller = RecedingHorizonController(ROBOT, RHCParams(solver=solver))
    controller.offline = OFFLINE
    controller._problem = controller._make_online_problem()
    return controller


def test_rhombus_vertices_match_the_paper():
    """The vertices (13) of U(theta) lie on the boundary H(theta) u = 1 and r_u is their inscribed radius."""
    w, r, b, d = ROBOT.max_wheel_rad_s, ROBOT.wheel_radius, PARAMS.b, ROBOT.wheel_distance
    for theta in np.linspace(-math.pi, math.pi, 13):
        rows = input_constraint_rows(ROBOT, theta, b)
        v1 = np.array([-w * r * math.cos(theta), -w * r * math.sin(theta)])
        v2 = np.array([2 * w * r * b * math.sin(theta) / d, -2 * w * r * b * math.cos(theta) / d])
        for vertex in (v1, -v1, v2, -v2):
            assert np.max(np.abs(rows @ vertex)) == pytest.approx(1.0)
        # Distance from the origin to each side = 1/||h_i||: all equal to r_u (Lemma 1).
        assert 1 / np.linalg.norm(rows, axis=1) == pytest.approx([input_ball_radius(ROBOT, b)] * 2)


def test_offline_solution_is_admissible():
    gain = OFFLINE.gain
    # Sign check of docs/method.md (section 5): Y Q^-1 negative definite, so -Y Q^-1 xi points at the reference.
    assert np.all(np.linalg.eigvals((gain + gain.T) / 2) < 0)
    assert np.min(np.linalg.eigvalsh(OFFLINE.Q)) >= PARAMS.vision_radius**2 * (1 - TOL)
    # Closed loop xi+ = (I + Ts K0) xi contracts.
    assert np.max(np.abs(np.linalg.eigvals(np.eye(2) + ROBOT.sample_time * gain))) < 1


def offline_problem(robot_name, xi0):
    robot = PRESETS[robot_name]
    return weights(robot, PARAMS), input_ball_radius(robot, PARAMS.b), PARAMS.vision_radius, np.array(xi0)


def smallest_eigenvalue(problem, solution):
    return min(np.linalg.eigvalsh(B)[0] for B in lmi20.offline_blocks(*problem, solution))


@settings(max_examples=25, deadline=None)
@given(
    robot_name=st.sampled_from(sorted(PRESETS)),
    xi0=st.tuples(st.floats(-0.9, 0.9), st.floats(-0.9, 0.9)),
)
def test_the_offline_problem_handed_to_clarabel_is_cvxpys(robot_name, xi0):
    """lmi20 (the default path, without cvxpy) and lmi_cvxpy solve the same problem (20): the same optimal
    gamma (to the certificate's shrink), and both points strictly inside the four blocks written out from
    the paper (a positive smallest eigenvalue, and the Cholesky test)."""
    problem = offline_problem(robot_name, xi0)
    direct, reference = lmi20.solve_offline(*problem), lmi_cvxpy.solve_offline(*problem)
    assert direct.gamma == pytest.approx(reference.gamma, rel=1e-4)
    for solution in (direct, reference):
        assert smallest_eigenvalue(problem, solution) > 0
        assert lmi20.blocks_pass(lmi20.offline_blocks(*problem, solution))


# Starts where Clarabel 0.11 stops at AlmostSolved (cvxpy: optimal_inaccurate), which a run once refused
# with that word: from a grid of 13 x 13 starts within 0.9 m, 20 of the 338 (both presets).
ALMOST_SOLVED = [
    ("khepera4", (-0.75, 0.29999999999999993)),
    ("khepera4", (-0.30000000000000004, -0.75)),
    ("khepera4", (-0.15000000000000002, 0.6)),
]


@pytest.mark.parametrize(("robot_name", "xi0"), ALMOST_SOLVED)
def test_an_inaccurate_offline_solution_is_certified_not_refused(robot_name, xi0):
    problem = offline_problem(robot_name, xi0)
    for path in (lmi20, lmi_cvxpy):
        assert smallest_eigenvalue(problem, path.solve_offline(*problem)) > 0


def test_a_point_outside_20_is_shrunk_inside_or_refused():
    """The certificate on points pushed outside on purpose: gamma lowered (the invariance block loses
    its margin) is brought back inside by a small shrink; a point far outside is refused."""
    problem = offline_problem("paper", (-0.6, 0.0))
    inside = lmi20.solve_offline(*problem)
    for push, shrink_at_most in ((1e-7, 1e-5), (1e-5, 1e-4)):
        outside = lmi23.Solution(inside.Q, inside.Y, inside.gamma * (1 - push))
        assert smallest_eigenvalue(problem, outside) < 0
        certified = lmi20.certify(*problem, outside)
        assert certified is not None and 0 < certified[1] <= shrink_at_most
        assert smallest_eigenvalue(problem, certified[0]) > 0
    far = lmi23.Solution(inside.Q, inside.Y, 0.5 * inside.gamma)
    assert lmi20.certify(*problem, far) is None


def test_the_closed_form_point_is_strictly_inside_20():
    for robot_name in PRESETS:
        for xi0 in ((0.0, 0.0), (-0.6, 0.0), (3.0, -4.0)):
            problem = offline_problem(robot_name, xi0)
            assert smallest_eigenvalue(problem, lmi20.strictly_feasible_point(*problem)) > 0


def test_the_conic_data_is_the_blocks_of_the_paper():
    """s = b - A x packs the blocks at x (lmi20.svec: Clarabel's triangle, off-diagonals times sqrt 2)."""
    problem = offline_problem("paper", (0.3, -0.2))
    A, b, sizes = lmi20.conic_data(*problem)
    x = np.random.default_rng(1).normal(size=lmi20.N_VARIABLES)
    blocks = lmi20.offline_blocks(*problem, lmi23.unpack(x))
    assert sizes == [block.shape[0] for block in blocks] == [3, 8, 4, 2]
    assert np.allclose(b - A @ x, np.concatenate([lmi20.svec(block) for block in blocks]), atol=1e-12)
    packed = lmi20.svec(blocks[1])
    assert packed @ packed == pytest.approx(np.sum(blocks[1] ** 2))  # the packing keeps the inner product


@settings(max_examples=60, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), angle=st.floats(0, 2 * math.pi), fraction=st.floats(0, 1))
def test_offline_fallback_satisfies_the_online_constraints(theta, angle, fraction):
    """(Q0, Y0) is feasible for (23) at any orientation: the wheel limit holds inside E0."""
    xi = point_in_e0(angle, fraction)
    wheels = wheels_for(OFFLINE.gain, theta, xi)
    assert np.max(np.abs(wheels)) <= ROBOT.max_wheel_rad_s * (1 + TOL)
    rows = input_constraint_rows(ROBOT, theta, PARAMS.b)
    # (23d) for the offline pair: h Y0 Q0^-1 Y0' h' <= 1 for each row.
    spread = rows @ OFFLINE.Y @ np.linalg.solve(OFFLINE.Q, OFFLINE.Y.T) @ rows.T
    assert np.max(np.diag(spread)) <= 1 + TOL


DEFAULT = online_controller()


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), angle=st.floats(0, 2 * math.pi), log_fraction=st.floats(-6, -0.0005))
def test_online_problem_feasible_inside_e0_and_respects_the_wheel_limit(theta, angle, log_fraction):
    """Proposition 2: for any orientation and error inside E0 the online problem is feasible; the
    default path solves it, down to errors of a micrometre (no degenerate band), and the certified
    gain keeps the wheels inside the limit (to rounding, not to a solver tolerance)."""
    xi = point_in_e0(angle, 10.0**log_fraction)
    gain, status = DEFAULT.gain(theta, xi)
    assert status == "ok" and DEFAULT.last_solution is not None
    wheels = wheels_for(gain, theta, xi)
    assert np.max(np.abs(wheels)) <= ROBOT.max_wheel_rad_s * (1 + 1e-9)


@pytest.mark.parametrize("solver", SOLVERS)
def test_tiny_errors_are_solved_on_every_path(solver):
    """The |xi|-scaled problem has the same data at 1 m and at 0.1 mm: no offline gain near xi = 0."""
    controller = online_controller(solver)
    for size in (1e-2, 1e-3, 1e-4):
        for theta in (0.0, 1.0, -2.5):
            gain, status = controller.gain(theta, np.array([size, -0.5 * size]))
            assert status == "ok" and controller.last_solution is not None, (solver, size, theta)
            assert not np.allclose(gain, OFFLINE.gain)


def test_the_step_exposes_its_ellipsoid():
    """Command.ellipsoid_q is Q_k of the applied step: it contains xi and lies inside E0 (Q_k <= Q0);
    the offline Q0 when the offline gain is applied."""
    window = ReferenceSource(EIGHT, ROBOT.sample_time).window(0)
    xi = point_in_e0(2.0, 0.3)
    command = DEFAULT.step(np.array([*(window.current - xi), 0.5]), window)
    assert command.status == "ok" and command.ellipsoid_q is not None
    q = command.ellipsoid_q
    assert xi @ np.linalg.solve(q, xi) <= 1 + 1e-9
    assert np.min(np.linalg.eigvalsh(OFFLINE.Q - q)) >= -1e-9 * np.max(np.abs(OFFLINE.Q))
    far = point_in_e0(0.7, 1.0) * 3
    command = DEFAULT.step(np.array([*(window.current - far), 0.4]), window)
    assert command.status == "fallback"
    np.testing.assert_array_equal(command.ellipsoid_q, OFFLINE.Q)


def test_without_numba_the_default_is_clarabel(monkeypatch, caplog):
    from khepera_rhc.controllers import rhc

    monkeypatch.setattr(rhc, "numba_available", lambda: False)
    controller = RecedingHorizonController(ROBOT, RHCParams())
    window = ReferenceSource(EIGHT, ROBOT.sample_time).window(0)
    with caplog.at_level("WARNING"):
        controller.start(np.array(EIGHT.start_pose, dtype=float), window)
    assert controller.solver == "clarabel"
    assert any("numba is not installed" in record.getMessage() for record in caplog.records)
    command = controller.step(np.array([*(window.current - [0.05, 0.02]), 0.3]), window)
    assert command.status == "ok" and controller.last_solution is not None


def test_zero_error_commands_nothing():
    controller = online_controller()
    window = ReferenceSource(EIGHT, ROBOT.sample_time).window(0)
    command = controller.step(np.array([*window.current, 1.0]), window)
    assert command.status == "ok" and np.all(command.wheels == 0)


def test_online_law_is_less_conservative_than_offline():
    """Near the reference the online gain is larger: it uses the rhombus, not the inscribed ball."""
    controller = online_controller()
    xi = np.array([0.02, -0.01])
    gain, status = controller.gain(0.3, xi)
    assert status == "ok"
    assert np.linalg.norm(gain @ xi) > 2 * np.linalg.norm(OFFLINE.gain @ xi)


@pytest.mark.parametrize("solver", SOLVERS)
def test_error_outside_e0_falls_back_and_stays_within_the_limit(solver):
    controller = online_controller(solver)
    far = point_in_e0(0.7, 1.0) * 3
    window = ReferenceSource(EIGHT, ROBOT.sample_time).window(0)
    pose = np.array([*(window.current - far), 0.4])
    command = controller.step(pose, window)
    assert command.status == "fallback"
    assert np.max(np.abs(command.wheels)) <= ROBOT.max_wheel_rad_s * (1 + 1e-9)
