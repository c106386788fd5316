"""The four competitor laws: hand-checked steps, saturation, Experiment 2, and closed loop on the paper's paths.

The expected numbers are computed here from the published formulas with plain numpy (and, for the MPCs,
prediction matrices built by simulating unit inputs), not with the modules' helpers.
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from khepera_rhc.controllers import make_controller
from khepera_rhc.controllers.base import unicycle_matrix
from khepera_rhc.errors import UsageError
from khepera_rhc.params import PRESETS
from khepera_rhc.reference import ReferenceSource, ReferenceWindow, unicycle_reference
from khepera_rhc.trajectories import CIRCLE, EIGHT, Trajectory

ROBOT = PRESETS["paper"]  # R = 0.021 m, D = 0.0884 m, W = 8.0655 rad/s, Ts = 0.15 s
R, D, W, TS = ROBOT.wheel_radius, ROBOT.wheel_distance, ROBOT.max_wheel_rad_s, ROBOT.sample_time
COMPETITORS = ["fl-pd", "blazic", "kuhne-mpc", "klancar-mpc"]
QX = np.diag([1.0, 1.0, 0.05])
QU = 0.001 * np.eye(2)


def wheels(v: float, omega: float) -> np.ndarray:
    return np.array([(v + omega * D / 2) / R, (v - omega * D / 2) / R])


def window(
    position, velocity=(0.0, 0.0), acceleration=(0.0, 0.0), *, heading=None, speed=None, turn_rate=None, rows: int = 1
) -> ReferenceWindow:
    """A window whose rows all hold the same sample; heading/speed/turn rate given or derived."""
    pos = np.tile(np.asarray(position, float), (rows, 1))
    vel = np.tile(np.asarray(velocity, float), (rows, 1))
    acc = np.tile(np.asarray(acceleration, float), (rows, 1))
    v_r, w_r, th_r = unicycle_reference(vel, acc, 0.0)
    fill = lambda given, derived: derived if given is None else np.full(rows, float(given))  # noqa: E731
    return ReferenceWindow(
        TS * np.arange(rows), pos, vel, acc, fill(heading, th_r), fill(speed, v_r), fill(turn_rate, w_r)
    )


def brute_prediction(a: list[np.ndarray], b: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """F, G of [x1..xN] = F x0 + G U by simulating x(i+1) = a_i x(i) + b_i u(i) for unit x0 and unit inputs."""
    n, m, steps = a[0].shape[0], b[0].shape[1], len(a)

    def simulate(x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        x, out = x0, []
        for i in range(steps):
            x = a[i] @ x + b[i] @ inputs[i * m : (i + 1) * m]
            out.append(x)
        return np.concatenate(out)

    f = np.column_stack([simulate(e, np.zeros(steps * m)) for e in np.eye(n)])
    g = np.column_stack([simulate(np.zeros(n), e) for e in np.eye(steps * m)])
    return f, g


def weighted_least_squares(g, target, steps):
    """argmin ||target - G U||^2_Q + ||U||^2_R with Q, R block diagonal copies of QX, QU."""
    q, r = np.kron(np.eye(steps), QX), np.kron(np.eye(steps), QU)
    return np.linalg.solve(g.T @ q @ g + r, g.T @ q @ target)


# --- hand-checked steps ------------------------------------------------------------------------------------


def test_fl_pd_two_steps_by_hand():
    # Robot at the origin facing +x; r = (0.1, 0.05), r' = (0.1, 0), r'' = (0.01, -0.02).
    # start: xi = |r'| = 0.1. Step 1: p' = (0.1, 0), u = r'' + (r - p) + 0.7 (r' - p') = (0.11, 0.03),
    # xi = 0.1 + 0.15 * 0.11 = 0.1165, omega = 0.03 / 0.1165 = 0.25751. Step 2: p' = (0.1165, 0),
    # u = (0.11 + 0.7 (0.1 - 0.1165), 0.03) = (0.09845, 0.03), xi = 0.1165 + 0.15 * 0.09845 = 0.1312675.
    ref = window((0.1, 0.05), (0.1, 0.0), (0.01, -0.02))
    pose = np.zeros(3)
    law = make_controller("fl-pd", ROBOT)
    law.start(pose, ref)
    first = law.step(pose, ref)
    np.testing.assert_allclose(first.wheels, wheels(0.1165, 0.03 / 0.1165), rtol=1e-12)
    np.testing.assert_allclose(first.demand, first.wheels)  # inside the limits: no saturation
    second = law.step(pose, ref)
    np.testing.assert_allclose(second.wheels, wheels(0.1312675, 0.03 / 0.1312675), rtol=1e-12)
    assert first.status == second.status == "ok"


def test_fl_pd_compensator_integrates_the_saturated_speed_and_start_resets_it():
    # r 0.5 m ahead and r' = (0.3, 0): u1 = 0.5, xi = 0.3 + 0.15 * 0.5 = 0.375 > R W = 0.169 m/s: the
    # wheels saturate at (W, W) and xi keeps R W, what the robot does, not 0.375.
    ref = window((0.5, 0.0), (0.3, 0.0))
    pose = np.zeros(3)
    law = make_controller("fl-pd", ROBOT)
    law.start(pose, ref)
    command = law.step(pose, ref)
    np.testing.assert_allclose(command.demand, wheels(0.375, 0.0))
    np.testing.assert_allclose(command.wheels, [W, W])
    assert law.compensator == pytest.approx(R * W)
    law.start(pose, ref)
    assert law.compensator == pytest.approx(0.3)
    np.testing.assert_allclose(law.step(pose, ref).demand, command.demand)


def test_fl_pd_keeps_away_from_the_singular_speed():
    # Reference at rest on the robot (Experiment 2 at k = 0): xi starts at min_speed, omega stays finite.
    law = make_controller("fl-pd", ROBOT, {"min_speed": 0.02})
    ref = window((0.0, 0.1))
    law.start(np.zeros(3), ref)
    assert law.compensator == 0.02
    command = law.step(np.zeros(3), ref)
    assert np.all(np.isfinite(command.wheels)) and np.all(np.abs(command.wheels) <= W * (1 + 1e-12))


def test_blazic_step_by_hand():
    # Robot at (1, 2) facing +y (theta = pi/2); the reference is 0.05 m ahead (robot x) and 0.05 m to the
    # left (robot y), i.e. at (0.95, 2.05) in the world, heading pi/2 + 0.05, v_r = 0.1, omega_r = 0.2.
    # e_x = e_y = 0.05, e_th = 0.05, e_s = sin 0.05, e_c = cos 0.05 - 1, s = (1 + e_c/7)^2 = 0.999643:
    # v = 0.1 cos 0.05 + 0.5 * 0.05 = 0.124875, omega = 0.2 + 5 * 0.1 * 0.05 s + 5 e_s s^2 = 0.474708.
    e_th = 0.05
    shaping = (1 + (math.cos(e_th) - 1) / 7) ** 2
    v = 0.1 * math.cos(e_th) + 0.5 * 0.05
    omega = 0.2 + 5 * 0.1 * 0.05 * shaping + 5 * math.sin(e_th) * shaping**2
    assert (v, omega) == pytest.approx((0.124875, 0.474708), abs=1e-6)
    ref = window((0.95, 2.05), heading=math.pi / 2 + e_th, speed=0.1, turn_rate=0.2)
    command = make_controller("blazic", ROBOT).step(np.array([1.0, 2.0, math.pi / 2]), ref)
    np.testing.assert_allclose(command.wheels, wheels(v, omega), rtol=1e-12)
    np.testing.assert_allclose(command.demand, command.wheels)


def test_blazic_wraps_the_heading_error():
    # theta_r - theta = 2 pi + 0.05 is the same error as 0.05.
    pose = np.array([1.0, 2.0, math.pi / 2])
    near = window((0.95, 2.05), heading=math.pi / 2 + 0.05, speed=0.1, turn_rate=0.2)
    turned = window((0.95, 2.05), heading=math.pi / 2 + 0.05 + 2 * math.pi, speed=0.1, turn_rate=0.2)
    law = make_controller("blazic", ROBOT)
    np.testing.assert_allclose(law.step(pose, near).wheels, law.step(pose, turned).wheels, rtol=1e-12)


def test_kuhne_one_step_horizon_by_hand():
    # Straight reference along +x, v_r = 0.1, omega_r = 0; robot 0.01 m ahead of it, same heading.
    # Np = 1: x~1 = (0.01 + Ts dv, 0, Ts dw); cost (0.01 + 0.15 dv)^2 + 0.001 dv^2 + 0.05 (0.15 dw)^2 + 0.001 dw^2
    # gives dw = 0, dv = -0.15 * 0.01 / (0.15^2 + 0.001) = -0.0015 / 0.0235 = -0.0638298; v = 0.0361702.
    law = make_controller("kuhne-mpc", ROBOT, {"horizon": 1})
    assert law.horizon == 1
    ref = window((0.0, 0.0), (0.1, 0.0), rows=2)
    command = law.step(np.array([0.01, 0.0, 0.0]), ref)
    np.testing.assert_allclose(command.wheels, wheels(0.1 - 0.0015 / 0.0235, 0.0), atol=1e-7)
    assert command.status == "ok"


def eight_window(k: int, rows: int) -> ReferenceWindow:
    source = ReferenceSource(EIGHT, TS, 1)
    for i in range(k):
        source.window(i, rows - 1)
    return source.window(k, rows - 1)


def test_kuhne_full_horizon_matches_the_unconstrained_optimum():
    # Small error on a curved stretch of the eight: the wheel limits are not active, so the QP's first
    # input is the weighted least-squares optimum over the linearized prediction.
    ref = eight_window(40, 11)
    pose = np.array([*(ref.position[0] + [0.01, -0.005]), ref.heading[0] + 0.03])
    a, b = [], []
    for v_r, th_r in zip(ref.speed[:10], ref.heading[:10]):
        a.append(np.array([[1, 0, -TS * v_r * math.sin(th_r)], [0, 1, TS * v_r * math.cos(th_r)], [0, 0, 1]]))
        b.append(TS * np.array([[math.cos(th_r), 0], [math.sin(th_r), 0], [0, 1]]))
    f, g = brute_prediction(a, b)
    x0 = np.array([0.01, -0.005, 0.03])
    deviation = weighted_least_squares(g, -f @ x0, 10)
    total = np.column_stack([ref.speed[:10], ref.turn_rate[:10]]).ravel() + deviation
    assert np.all(np.abs(np.kron(np.eye(10), np.linalg.inv(unicycle_matrix(ROBOT))) @ total) < W)  # inactive
    command = make_controller("kuhne-mpc", ROBOT).step(pose, ref)
    np.testing.assert_allclose(command.wheels, wheels(*total[:2]), atol=1e-6)


def test_kuhne_respects_the_wheel_limits_with_a_large_error():
    ref = eight_window(40, 11)
    pose = np.array([*(ref.position[0] + [0.4, -0.3]), ref.heading[0] + 2.0])
    command = make_controller("kuhne-mpc", ROBOT).step(pose, ref)
    assert command.status == "ok"
    assert np.max(np.abs(command.demand)) == pytest.approx(W, rel=1e-6)  # a wheel at its limit
    assert np.all(np.abs(command.wheels) <= W * (1 + 1e-9))


def test_kuhne_falls_back_to_the_saturated_feedforward(monkeypatch):
    law = make_controller("kuhne-mpc", ROBOT)

    def broken(*args, **kwargs):
        raise cp.SolverError("numerical breakdown")

    monkeypatch.setattr(law._problem, "solve", broken)
    ref = window((0.0, 0.0), (0.3, 0.0), rows=11)  # v_r = 0.3 m/s > R W: the feedforward saturates
    command = law.step(np.zeros(3), ref)
    assert command.status == "fallback"
    np.testing.assert_allclose(command.wheels, [W, W])
    np.testing.assert_allclose(command.demand, wheels(0.3, 0.0))


def test_klancar_one_step_horizon_by_hand():
    # Reference 0.02 m ahead along +x, same heading, v_r = 0.1, omega_r = 0: e = (0.02, 0, 0), A e = e,
    # Ar e = (0.013, 0, 0), B u = (-0.15 u1, 0, -0.15 u2). Minimizing ||Ar e - A e - B u||^2_Q + 0.001 ||u||^2:
    # (-0.007 + 0.15 u1)^2 + 0.001 u1^2 -> u1 = 0.15 * 0.007 / 0.0235 = 0.0446809, u2 = 0;
    # v = v_r cos(0) + u1 = 0.1446809 (speeds up to catch the reference), omega = 0.
    law = make_controller("klancar-mpc", ROBOT, {"horizon": 1})
    command = law.step(np.zeros(3), window((0.02, 0.0), (0.1, 0.0), rows=2))
    np.testing.assert_allclose(command.wheels, wheels(0.1 + TS * 0.007 / (TS**2 + 0.001), 0.0), rtol=1e-12)


def test_klancar_full_horizon_matches_the_closed_form():
    ref = eight_window(40, 11)
    theta = ref.heading[0] - 0.03
    pose = np.array([*(ref.position[0] - [0.01, -0.005]), theta])
    c, s = math.cos(theta), math.sin(theta)
    e = np.array([c * 0.01 - s * 0.005, -s * 0.01 - c * 0.005, 0.03])  # (r - p) in the robot frame
    a = [np.eye(3) + TS * np.array([[0, w, 0], [-w, 0, v], [0, 0, 0]]) for v, w in zip(ref.speed, ref.turn_rate)]
    b = [TS * np.array([[-1.0, 0], [0, 0], [0, -1]])] * 10
    f, g = brute_prediction(a[:10], b)
    desired = np.concatenate([0.65**i * e for i in range(1, 11)])
    u_b = weighted_least_squares(g, desired - f @ e, 10)[:2]
    command = make_controller("klancar-mpc", ROBOT).step(pose, ref)
    expected = wheels(ref.speed[0] * math.cos(0.03) + u_b[0], ref.turn_rate[0] + u_b[1])
    np.testing.assert_allclose(command.wheels, expected, rtol=1e-9)


# --- saturation, parameters ----------------------------------------------------------------------------------

finite = lambda lo, hi: st.floats(lo, hi, allow_nan=False)  # noqa: E731


@st.composite
def situations(draw):
    pose = np.array([draw(finite(-2, 2)), draw(finite(-2, 2)), draw(finite(-20, 20))])
    p, v, a = (np.array([draw(finite(-lim, lim)), draw(finite(-lim, lim))]) for lim in (2.0, 1.0, 3.0))
    t = TS * np.arange(11)[:, None]
    vel = v + a * t
    v_r, w_r, th_r = unicycle_reference(vel, np.tile(a, (11, 1)), draw(finite(-20, 20)))
    ref = ReferenceWindow(t[:, 0], p + v * t + a * t**2 / 2, vel, np.tile(a, (11, 1)), th_r, v_r, w_r)
    return pose, ref, draw(st.integers(0, 3))


@pytest.mark.parametrize("name", COMPETITORS)
@settings(max_examples=40, deadline=None)
@given(situation=situations())
def test_wheels_never_exceed_the_limit(name, situation):
    pose, ref, warmup = situation
    law = make_controller(name, ROBOT)
    law.start(pose, ref)
    for _ in range(warmup + 1):  # a few steps, so fl-pd's compensator is not at its initial value
        command = law.step(pose, ref)
        assert np.all(np.isfinite(command.wheels))
        assert np.all(np.abs(command.wheels) <= W * (1 + 1e-9))


@pytest.mark.parametrize(
    "name, overrides, message",
    [
        ("fl-pd", {"kd1": 0.0}, "controller.fl-pd.kd1 must be > 0"),
        ("fl-pd", {"min_speed": -1.0}, "controller.fl-pd.min_speed must be > 0"),
        ("blazic", {"a": 2.0}, "controller.blazic.a must be > 2"),
        ("blazic", {"n": 0}, "controller.blazic.n must be an integer from 1 to 10"),
        ("blazic", {"n": 1.5}, "controller.blazic.n must be an integer"),
        ("kuhne-mpc", {"horizon": 0}, "controller.kuhne-mpc.horizon must be an integer from 1 to 20"),
        ("kuhne-mpc", {"state_weight": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "state_weight must be symmetric positive"),
        ("klancar-mpc", {"decay": [[1, 0, 0], [0, 0.5, 0], [0, 0, 0.5]]}, "decay (Ar) must have all eigenvalues"),
        ("klancar-mpc", {"input_weight": [[1, 2], [2, 1]]}, "input_weight must be symmetric positive"),
        ("klancar-mpc", {"gain": 1.0}, "unknown key controller.klancar-mpc.gain"),
    ],
)
def test_bad_parameters_are_one_line_usage_errors(name, overrides, message):
    with pytest.raises(UsageError, match=message.replace("(", r"\(").replace(")", r"\)")) as info:
        make_controller(name, ROBOT, overrides)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", COMPETITORS)
def test_registry_builds_each_competitor(name):
    law = make_controller(name, ROBOT)
    assert law.name == name
    assert law.horizon == (10 if name.endswith("mpc") else 0)


# --- Experiment 2 ---------------------------------------------------------------------------------------------


def test_experiment_2_hides_derivatives_and_preview():
    source = ReferenceSource(EIGHT, TS, experiment=2)
    points = [EIGHT.position(k * TS) for k in range(6)]
    for k in range(6):
        ref = source.window(k, 10)
        assert ref.position.shape == (11, 2)
        np.testing.assert_array_equal(ref.position, np.tile(points[k], (11, 1)))  # preview held at r(k)
        velocity = (points[k] - points[k - 1]) / TS if k >= 1 else np.zeros(2)
        acceleration = (points[k] - 2 * points[k - 1] + points[k - 2]) / TS**2 if k >= 2 else np.zeros(2)
        np.testing.assert_allclose(ref.velocity, np.tile(velocity, (11, 1)), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(ref.acceleration, np.tile(acceleration, (11, 1)), rtol=1e-9, atol=1e-12)
        assert np.ptp(ref.speed) == np.ptp(ref.turn_rate) == np.ptp(ref.heading) == 0


@pytest.mark.parametrize("name", ["fl-pd", "kuhne-mpc", "klancar-mpc"])
def test_preview_and_derivatives_change_the_command(name):
    windows = {}
    for experiment in (1, 2):
        source = ReferenceSource(EIGHT, TS, experiment=experiment)
        for k in range(6):
            windows[experiment] = source.window(k, 10)
    pose = np.array([*(windows[1].position[0] + [0.02, -0.01]), windows[1].heading[0] + 0.1])
    commands = {}
    for experiment, ref in windows.items():
        law = make_controller(name, ROBOT)
        law.start(pose, ref)
        commands[experiment] = law.step(pose, ref).wheels
    assert np.max(np.abs(commands[1] - commands[2])) > 1e-3


# --- closed loop --------------------------------------------------------------------------------------------


def advance(pose: np.ndarray, wheel_speeds: np.ndarray) -> np.ndarray:
    """Exact unicycle motion with the wheel speeds held for Ts (an arc, or a segment if omega = 0)."""
    v, omega = unicycle_matrix(ROBOT) @ wheel_speeds
    x, y, theta = pose
    turn = omega * TS
    if abs(turn) < 1e-12:
        return np.array([x + v * TS * math.cos(theta), y + v * TS * math.sin(theta), theta])
    radius = v / omega
    return np.array(
        [
            x + radius * (math.sin(theta + turn) - math.sin(theta)),
            y - radius * (math.cos(theta + turn) - math.cos(theta)),
            theta + turn,
        ]
    )


def track(name: str, trajectory: Trajectory, experiment: int) -> np.ndarray:
    """Tracking errors ||r(k) - p_c(k)|| of a whole run from the trajectory's start pose."""
    law = make_controller(name, ROBOT)
    source = ReferenceSource(trajectory, TS, experiment)
    pose = np.array(trajectory.start_pose, dtype=float)
    errors = []
    for k in range(int(round(trajectory.duration / TS)) + 1):
        ref = source.window(k, law.horizon)
        if k == 0:
            law.start(pose, ref)
        command = law.step(pose, ref)
        assert command.status == "ok" and np.all(np.abs(command.wheels) <= W * (1 + 1e-9))
        errors.append(np.linalg.norm(ref.position[0] - pose[:2]))
        pose = advance(pose, command.wheels)
    return np.array(errors)


@pytest.mark.parametrize("trajectory", [EIGHT, CIRCLE], ids=["eight", "circle"])
@pytest.mark.parametrize("name", COMPETITORS)
def test_closed_loop_tracks_the_papers_trajectories(name, trajectory):
    # Measured (Experiment 1): the mean error over the last half is 0.01-0.017 m on the eight (its
    # middle crossing asks for 0.19 m/s > R W = 0.169 m/s) and below 0.004 m on the circle.
    errors = track(name, trajectory, experiment=1)
    assert errors[len(errors) // 2 :].mean() < 0.03
    assert errors[-1] < 0.05
