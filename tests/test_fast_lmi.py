"""The fast online step (fast_lmi.py) against the plain cvxpy path: the same problem, the same solution."""

import math

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from khepera_rhc.bench import admissible_states, measure
from khepera_rhc.controllers.base import unicycle_matrix
from khepera_rhc.controllers.fast_lmi import FastOnlineProblem
from khepera_rhc.controllers.rhc import (
    OnlineProblem,
    RecedingHorizonController,
    RHCParams,
    input_constraint_rows,
    linearizing_matrix,
    make_online,
    solve_offline,
)
from khepera_rhc.errors import UsageError
from khepera_rhc.params import PRESETS

pytestmark = pytest.mark.filterwarnings("ignore:Solution may be inaccurate")  # the plain path, near 0

# Both paths hand Clarabel the same cone program with the same settings, so they agree to rounding
# (1e-15 measured). A looser match would not mean "the same solution": (23) minimizes gamma alone, its
# optimal (Q, Y) are not unique, and a differently posed but equivalent program (chordal decomposition
# off, other tolerances) moves the gain by up to 4e-2 while gamma agrees to 1e-6.
GAIN_TOL = 1e-9


@pytest.fixture(scope="module", params=["khepera4", "paper"])
def setup(request):
    robot = PRESETS[request.param]
    params = RHCParams()
    offline = solve_offline(robot, params, np.array([-0.6, 0.0]))  # the eight's start
    return robot, params, offline, FastOnlineProblem(robot, params, offline), OnlineProblem(robot, params, offline)


def e0_point(offline, angle, fraction):
    values, vectors = np.linalg.eigh(offline.Q)
    root = vectors @ np.diag(np.sqrt(values)) @ vectors.T
    return root @ (fraction * np.array([math.cos(angle), math.sin(angle)]))


def cases(offline, n=50, seed=0):
    """Random orientations with errors inside E0: uniform, near the boundary, near zero."""
    rng = np.random.default_rng(seed)
    fractions = list(np.sqrt(rng.uniform(0, 1, n - 16)))
    fractions += [1 - 10.0**-e for e in (2, 3, 4, 6, 8, 10)] + [1.0]  # towards and on the boundary of E0
    fractions += [10.0**-e for e in (1, 2, 3, 4, 5, 6, 8, 10)] + [0.0]  # towards and at xi = 0
    for fraction in fractions:
        yield float(rng.uniform(-math.pi, math.pi)), e0_point(offline, rng.uniform(0, 2 * math.pi), fraction)


def test_conic_data_is_what_cvxpy_hands_to_clarabel(setup):
    robot, params, offline, fast, plain = setup
    rng = np.random.default_rng(1)
    for _ in range(5):
        theta, xi = rng.uniform(-math.pi, math.pi), rng.normal(size=2) * 0.3
        rows = input_constraint_rows(robot, theta, params.b)
        a, b = fast.data(xi, rows)
        plain.xi.value, plain.rows.value = xi.reshape(2, 1), rows
        data, _, _ = plain.problem.get_problem_data(cp.CLARABEL)
        mapped = sp.csc_matrix((a, fast._indices, fast._indptr), shape=fast._shape).toarray()
        assert np.allclose(mapped, sp.csc_matrix(data["A"]).toarray(), rtol=0, atol=1e-12)
        assert np.allclose(b, data["b"], rtol=0, atol=1e-12)
        assert np.array_equal(fast._q, data["c"])


def test_fast_equals_plain_over_random_states(setup):
    robot, params, offline, fast, plain = setup
    solved = 0
    for theta, xi in cases(offline):
        rows = input_constraint_rows(robot, theta, params.b)
        fast_gain, plain_gain = fast.solve(xi, rows), plain.solve(xi, rows)
        assert (fast_gain is None) == (plain_gain is None), (theta, xi, fast.last_status, plain.problem.status)
        if fast_gain is None:
            continue
        solved += 1
        np.testing.assert_allclose(fast_gain, plain_gain, rtol=0, atol=GAIN_TOL)
        assert fast.last_gamma() == pytest.approx(float(plain.gamma.value), rel=1e-9)
    assert solved >= 40  # the sweep is not vacuous: all but the degenerate neighbourhood of 0 solve


def test_wheel_speeds_respect_the_limit(setup):
    """The default controller's command, online gain or (when the solver is not sure: AlmostSolved near
    the boundary of E0 or near 0) the offline fallback, stays inside the wheel limit."""
    robot, params, offline, _, _ = setup
    controller = RecedingHorizonController(robot, params)
    controller.offline = offline
    controller._problem = controller._make_online_problem(offline)
    assert isinstance(controller._problem, FastOnlineProblem)
    statuses = []
    for theta, xi in cases(offline, seed=2):
        gain, status = controller.gain(theta, xi)
        statuses.append(status)
        v, omega = linearizing_matrix(theta, params.b) @ (-gain @ xi)
        wheels = np.linalg.solve(unicycle_matrix(robot), [v, omega])
        assert np.max(np.abs(wheels)) <= robot.max_wheel_rad_s * (1 + 1e-4), (theta, xi, status)
    assert statuses.count("ok") >= 40


def test_outside_e0_is_infeasible_on_both_paths(setup):
    robot, params, offline, fast, plain = setup
    for theta, fraction in [(0.3, 1.5), (-2.0, 3.0), (2.9, 1.05)]:
        xi = e0_point(offline, theta, fraction)
        rows = input_constraint_rows(robot, theta, params.b)
        assert fast.solve(xi, rows) is None
        assert plain.solve(xi, rows) is None
        assert fast.last_status != "Solved"


def test_non_finite_input_returns_none(setup):
    robot, params, _, fast, _ = setup
    assert fast.solve(np.array([np.nan, 0.0]), input_constraint_rows(robot, 0.0, params.b)) is None


def test_fast_is_the_default_and_cvxpy_stays_selectable():
    robot = PRESETS["khepera4"]
    assert RHCParams().solver == "fast"
    window_pose = np.array([0.6, 0.0, math.pi])
    from khepera_rhc.reference import ReferenceSource
    from khepera_rhc.trajectories import EIGHT

    window = ReferenceSource(EIGHT, robot.sample_time).window(0)
    default = make_online(robot, {})
    default.start(window_pose, window)
    assert isinstance(default._problem, FastOnlineProblem)
    plain = RecedingHorizonController(robot, RHCParams(solver="cvxpy"))
    plain.start(window_pose, window)
    assert isinstance(plain._problem, OnlineProblem)
    a, b = default.step(window_pose, window), plain.step(window_pose, window)
    np.testing.assert_allclose(a.wheels, b.wheels, rtol=0, atol=1e-9)


def test_admissible_states_lie_in_e0(setup):
    _, _, offline, _, _ = setup
    theta, xi = admissible_states(offline.Q, 500, 3)
    assert np.all((-math.pi <= theta) & (theta < math.pi))
    inside = np.einsum("ki,ij,kj->k", xi, np.linalg.inv(offline.Q), xi)
    assert np.all(inside <= 1 + 1e-12) and np.max(inside) > 0.9


def test_bench_reports_both_paths():
    result = measure(3, seed=0)
    for key in ("median_ms", "p99_ms", "max_ms", "baseline_median_ms", "baseline_p99_ms", "speedup"):
        assert result[key] > 0
    assert result["steps"] == 3 and result["max_abs_gain_difference"] <= GAIN_TOL


def test_bench_rejects_no_steps():
    with pytest.raises(UsageError):
        measure(0)
