import math
import textwrap

import numpy as np
import pytest

from drivers.protocol import FIRMWARE_MAX_SPEED
from khepera_rhc.controllers import REGISTRY
from khepera_rhc.errors import UsageError
from khepera_rhc.params import PRESETS, load_config
from khepera_rhc.reference import ReferenceSource
from khepera_rhc.trajectories import CIRCLE, EIGHT, load_trajectory, parse_pose


def test_paper_trajectories_and_start_poses():
    assert EIGHT.duration == 44 and EIGHT.start_pose == (0.6, 0.0, math.pi)
    assert CIRCLE.duration == 24 and CIRCLE.start_pose == (0.3, 0.3, math.pi)
    assert EIGHT.position(3.5 * math.pi) == pytest.approx([0.0, 0.6])
    assert CIRCLE.position(1.0) == pytest.approx([0.3 * math.sin(1 / 3.8), 0.3 * math.cos(1 / 3.8)])


@pytest.mark.parametrize("trajectory", [EIGHT, CIRCLE])
def test_derivatives_match_finite_differences(trajectory):
    t = np.linspace(0.5, trajectory.duration - 0.5, 50)
    h = 1e-5
    p_plus, v_plus, _ = trajectory.sample(t + h)
    p_minus, v_minus, _ = trajectory.sample(t - h)
    _, v, a = trajectory.sample(t)
    assert v == pytest.approx((p_plus - p_minus) / (2 * h), abs=1e-7)
    assert a == pytest.approx((v_plus - v_minus) / (2 * h), abs=1e-6)


def test_units_of_the_presets():
    k4, paper = PRESETS["khepera4"], PRESETS["paper"]
    assert k4.metres_per_pulse * 1000 == pytest.approx(0.006781, rel=1e-3)
    assert k4.to_units(k4.max_wheel_rad_s) == pytest.approx(k4.max_speed)
    assert paper.max_wheel_rad_s == pytest.approx(8.0655)
    assert paper.wheel_distance == 0.0884


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_csv_trajectory_interpolates_and_reads_its_start(tmp_path):
    path = write(tmp_path, "line.csv", "# start: 0,0,0\nt,x,y\n0,0,0\n2,1,0\n4,1,1\n")
    trajectory = load_trajectory(str(path))
    assert trajectory.duration == 4 and trajectory.start_pose == (0.0, 0.0, 0.0)
    pos, vel, _ = trajectory.sample([1.0, 3.0, 10.0])
    assert pos == pytest.approx(np.array([[0.5, 0], [1, 0.5], [1, 1]]))
    assert vel == pytest.approx(np.array([[0.5, 0], [0, 0.5], [0, 0]]))


@pytest.mark.parametrize(
    "text, message",
    [
        ("t,x\n0,0\n1,1\n", "missing column"),
        ("t,x,y\n0,0,0\n1,nan,0\n", "NaN"),
        ("t,x,y\n0,0,0\n1,1,0\n1,2,0\n", "increase strictly"),
        ("t,x,y\n0,0,0\n1,a,0\n", "must be numbers"),
        ("t,x,y\n0,0,0\n", "at least two"),
    ],
)
def test_bad_csv_trajectories(tmp_path, text, message):
    with pytest.raises(UsageError, match=message):
        load_trajectory(str(write(tmp_path, "bad.csv", text)))


def test_unknown_trajectory_and_missing_file():
    with pytest.raises(UsageError, match="unknown trajectory") as refused:
        load_trajectory("square")
    assert "did you mean" not in str(refused.value) and "'zenoh'" in str(refused.value)
    with pytest.raises(UsageError, match="did you mean 'eight'"):
        load_trajectory("eigth")
    with pytest.raises(UsageError, match="does not exist"):
        load_trajectory("/nonexistent/path.csv")


@pytest.mark.parametrize("text", ["1,2", "a,b,c", "1,2,3,4", "1,nan,0", ""])
def test_bad_start_pose(text):
    with pytest.raises(UsageError, match="three numbers"):
        parse_pose(text)


def test_toml_overrides_and_validation(tmp_path):
    good = write(
        tmp_path,
        "good.toml",
        """
        [robot]
        wheel_distance = 0.1047
        [controller.rhc]
        b = 0.05
    """,
    )
    config = load_config("khepera4", good, known_controllers=REGISTRY)
    assert config.robot.wheel_distance == 0.1047
    assert config.controllers["rhc"] == {"b": 0.05}
    from khepera_rhc.controllers import make_controller

    assert make_controller("rhc", config.robot, {"solver": "cvxpy"}).params.solver == "cvxpy"
    bad_cases = {
        "[robot]\nsample_time = -1\n": "sample_time",
        "[robot]\nmax_speed = 5000\n": f"1 to {FIRMWARE_MAX_SPEED}",
        "[robot]\nwheel_radius = 'big'\n": "finite number",
        "[robot]\ncolour = 1\n": "unknown key robot.colour",
        "[wheels]\nx = 1\n": "unknown section",
        "[controller.pid]\nkp = 1\n": r"unknown controller section\(s\) in .*\[controller.pid\]; known: rhc,",
        "[robot\n": "not valid TOML",
    }
    for text, message in bad_cases.items():
        with pytest.raises(UsageError, match=message):
            load_config("khepera4", write(tmp_path, "bad.toml", text), known_controllers=REGISTRY)
    with pytest.raises(UsageError, match="does not exist"):
        load_config("khepera4", tmp_path / "missing.toml", known_controllers=REGISTRY)
    with pytest.raises(UsageError, match="unknown robot preset"):
        load_config("khepera3", None, known_controllers=REGISTRY)


def test_controller_parameter_validation():
    from khepera_rhc.controllers import make_controller

    robot = PRESETS["khepera4"]
    for overrides, message in [
        ({"b": 0.0}, r"controller\.rhc\.b must be from 0\.01 to 0\.3 m, got 0"),
        ({"vision_radius": -1.0}, "vision_radius"),
        ({"Qx": [[1, 0], [0, -1]]}, "positive definite"),
        ({"Qu": [[1, 2], [3, 4]]}, "positive definite"),
        ({"Qx": [[1, 0]]}, "matrix"),
        ({"solver": "mosek"}, "solver must be"),
        ({"solver": 3}, "must be a string"),
    ]:
        with pytest.raises(UsageError, match=message):
            make_controller("rhc", robot, overrides)
    with pytest.raises(UsageError, match="unknown controller"):
        make_controller("pid", robot)


def test_experiment_two_sees_only_the_current_point():
    ts = PRESETS["khepera4"].sample_time
    one, two = ReferenceSource(EIGHT, ts, 1), ReferenceSource(EIGHT, ts, 2)
    for k in range(4):
        w1, w2 = one.window(k, 10), two.window(k, 10)
    assert w1.current == pytest.approx(w2.current)
    assert np.all(w2.position == w2.position[0])  # preview held at r(k)
    r = [EIGHT.position(i * ts) for i in range(4)]
    assert w2.velocity[0] == pytest.approx((r[3] - r[2]) / ts)
    assert w2.acceleration[0] == pytest.approx((r[3] - 2 * r[2] + r[1]) / ts**2)
    assert not np.allclose(w1.position[-1], w1.position[0])  # Experiment 1 does preview
    assert w1.velocity[0] == pytest.approx(EIGHT.sample(3 * ts)[1][0])
