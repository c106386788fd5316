"""The Clarabel path (fast_lmi.py) against the plain cvxpy path: the same scaled problem, the same
Clarabel call, so the same solution; the solver registry; the bench's report."""

import math

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from khepera_rhc.bench import admissible_states, measure
from khepera_rhc.controllers import lmi23
from khepera_rhc.controllers.base import unicycle_matrix
from khepera_rhc.controllers.fast_lmi import FastOnlineProblem
from khepera_rhc.controllers.ipm import IpmOnlineProblem
from khepera_rhc.controllers.lmi_cvxpy import PlainOnlineProblem
from khepera_rhc.controllers.rhc import (
    RecedingHorizonController,
    RHCParams,
    input_constraint_rows,
    linearizing_matrix,
    make_online,
    solve_offline,
    weights,
)
from khepera_rhc.errors import UsageError
from khepera_rhc.params import PRESETS

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate")  # the plain path, near 0

# Both paths hand Clarabel the same cone program with the same settings, so they agree to rounding
# (1e-15 measured). This is a test of the data map, not of the solution: (23) minimizes gamma alone, its
# optimal (Q, Y) are not unique, and different solvers are compared by gamma and certified feasibility
# (tests/test_solvers.py).
GAIN_TOL = 1e-9


@pytest.fixture(scope="module", params=["khepera4", "paper"])
def setup(request):
    robot = PRESETS[request.param]
    params = RHCParams()
    offline = solve_offline(robot, params, np.array([-0.6, 0.0]))  # the eight's start
    problem_weights = weights(robot, params)
    return robot, params, offline, FastOnlineProblem(problem_weights), PlainOnlineProblem(problem_weights)


def instance(robot, params, offline, theta, xi):
    return lmi23.scaled_instance(xi, input_constraint_rows(robot, theta, params.b), offline.Q)


def e0_point(offline, angle, fraction):
    values, vectors = np.linalg.eigh(offline.Q)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    return root @ (fraction * np.array([math.cos(angle), math.sin(angle)]))


def cases(offline, n=50, seed=0):
    """Random orientations with errors inside E0: uniform, near the boundary, near zero."""
    rng = np.random.default_rng(seed)
    fractions = list(np.sqrt(rng.uniform(0, 1, n - 16)))
    fractions += [1 - 10.0**-e for e in (2, 3, 4, 6, 8, 10)] + [1.0]  # towards and on the boundary of E0
    fractions += [10.0**-e for e in (1, 2, 3, 4, 5, 6, 8, 10)] + [1e-3]  # towards xi = 0
    for fraction in fractions:
        yield float(rng.uniform(-math.pi, math.pi)), e0_point(offline, rng.uniform(0, 2 * math.pi), fraction)


def test_conic_data_is_what_cvxpy_hands_to_clarabel(setup):
    robot, params, offline, fast, plain = setup
    rng = np.random.default_rng(1)
    for _ in range(5):
        theta, xi = rng.uniform(-math.pi, math.pi), rng.normal(size=2) * 0.3
        scaled = instance(robot, params, offline, theta, xi)
        a, b = fast.data(scaled)
        plain.model.set(scaled)
        data, _, _ = plain.model.problem.get_problem_data(cp.CLARABEL)
        mapped = sp.csc_matrix((a, fast._indices, fast._indptr), shape=fast._shape).toarray()
        assert np.allclose(mapped, sp.csc_matrix(data["A"]).toarray(), rtol=0, atol=1e-12)
        assert np.allclose(b, data["b"], rtol=0, atol=1e-12)
        assert np.array_equal(fast._q, data["c"])


def test_fast_equals_plain_over_random_states(setup):
    robot, params, offline, fast, plain = setup
    solved = 0
    for theta, xi in cases(offline):
        if not np.hypot(*xi) > 0 or xi @ np.linalg.solve(offline.Q, xi) >= 1:
            continue
        scaled = instance(robot, params, offline, theta, xi)
        start = lmi23.strictly_feasible_point(scaled, weights(robot, params))
        fast_found, plain_found = fast.solve(scaled, start), plain.solve(scaled, start)
        assert (fast_found is None) == (plain_found is None), (theta, xi, fast.last_status, plain.last_status)
        if fast_found is None:
            continue
        solved += 1
        np.testing.assert_allclose(fast_found.gain, plain_found.gain, rtol=0, atol=GAIN_TOL)
        assert fast_found.gamma == pytest.approx(plain_found.gamma, rel=1e-9)
    assert solved >= 40  # the sweep is not vacuous: scaled, every state inside E0 solves


def test_wheel_speeds_respect_the_limit(setup):
    """The default controller's command, certified online gain or offline fallback, stays inside the
    wheel limit, to rounding."""
    robot, params, offline, _, _ = setup
    controller = RecedingHorizonController(robot, params)
    controller.offline = offline
    controller._problem = controller._make_online_problem()
    assert isinstance(controller._problem, IpmOnlineProblem)
    solved = 0
    for theta, xi in cases(offline, seed=2):
        gain, status = controller.gain(theta, xi)
        v, omega = linearizing_matrix(theta, params.b) @ (-gain @ xi)
        wheels = np.linalg.solve(unicycle_matrix(robot), [v, omega])
        assert np.max(np.abs(wheels)) <= robot.max_wheel_rad_s * (1 + 1e-9), (theta, xi, status)
        # Within 1e-4 of the boundary of E0, (23) is nearly infeasible (Q0 >= Q >= xi xi' leaves Q ~ Q0)
        # and the solver may not converge; the offline gain is then (nearly) the only feasible one.
        if 1 - xi @ np.linalg.solve(offline.Q, xi) >= 1e-4:
            assert status == "ok", (theta, xi)
            solved += 1
    assert solved >= 45


def test_outside_e0_is_infeasible_on_both_paths(setup):
    robot, params, offline, fast, plain = setup
    for theta, fraction in [(0.3, 1.5), (-2.0, 3.0), (2.9, 1.05)]:
        xi = e0_point(offline, theta, fraction)
        scaled = instance(robot, params, offline, theta, xi)
        start = lmi23.Solution(offline.Q, offline.Y, offline.gamma)
        assert fast.solve(scaled, start) is None
        assert plain.solve(scaled, start) is None
        assert fast.last_status != "Solved"


def test_non_finite_input_returns_none(setup):
    robot, params, offline, fast, _ = setup
    scaled = lmi23.Instance(1.0, np.array([np.nan, 0.0]), input_constraint_rows(robot, 0.0, params.b), offline.Q)
    assert fast.solve(scaled, None) is None


def test_ipm_is_the_default_and_the_others_stay_selectable():
    robot = PRESETS["khepera4"]
    assert RHCParams().solver == "ipm"
    window_pose = np.array([0.6, 0.0, math.pi])
    from khepera_rhc.reference import ReferenceSource
    from khepera_rhc.trajectories import EIGHT

    window = ReferenceSource(EIGHT, robot.sample_time).window(0)
    default = make_online(robot, {})
    default.start(window_pose, window)
    assert isinstance(default._problem, IpmOnlineProblem)
    pose = window_pose + [0.2, -0.1, 0.3]
    commands = {"ipm": default.step(pose, window)}
    for name, kind in (("clarabel", FastOnlineProblem), ("cvxpy", PlainOnlineProblem)):
        other = RecedingHorizonController(robot, RHCParams(solver=name))
        other.start(window_pose, window)
        assert isinstance(other._problem, kind)
        commands[name] = other.step(pose, window)
    assert all(command.status == "ok" for command in commands.values())
    # The optimum is a face: the commands differ, but each is certified and within the limit.
    for command in commands.values():
        assert np.max(np.abs(command.wheels)) <= robot.max_wheel_rad_s * (1 + 1e-9)


def test_unknown_solver_is_refused():
    with pytest.raises(UsageError, match="solver must be one of ipm, clarabel, cvxpy"):
        make_online(PRESETS["khepera4"], {"solver": "fast"})


def test_admissible_states_lie_in_e0(setup):
    _, _, offline, _, _ = setup
    theta, xi = admissible_states(offline.Q, 500, 3)
    assert np.all((-math.pi <= theta) & (theta < math.pi))
    inside = np.einsum("ki,ij,kj->k", xi, np.linalg.inv(offline.Q), xi)
    assert np.all(inside <= 1 + 1e-12) and np.max(inside) > 0.9


def test_bench_reports_both_paths():
    result = measure(4, seed=0)
    for key in ("median_ms", "p99_ms", "max_ms", "baseline_median_ms", "baseline_p99_ms", "speedup"):
        assert result[key] > 0
    assert result["steps"] == 4 and result["solver"] == "ipm"
    assert result["certified"] == 1.0 and result["fallbacks"] == 0
    assert result["gamma_compared"] == 4 and 0 <= result["gamma_rel_err_max"] <= 1e-6


def test_bench_rejects_no_steps():
    with pytest.raises(UsageError):
        measure(0)
