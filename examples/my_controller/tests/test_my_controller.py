"""pointb drives point B onto the paper's circle, within the wheel limit (on the ideal robot: fast)."""

import numpy as np

import khepera_rhc


def test_point_b_settles_on_the_circle_within_the_wheel_limit(tmp_path):
    run = khepera_rhc.simulate("circle", controller="pointb", robot="paper", log=tmp_path / "circle.csv")
    b = run.summary.controller_params["b"]  # m: B is b ahead of the axle centre
    error_b = np.hypot(run.x_ref - run.x - b * np.cos(run.theta), run.y_ref - run.y - b * np.sin(run.theta))
    assert run.summary.exit == "completed" and run.summary.max_abs_cmd <= run.summary.robot["max_speed"]
    assert error_b[run.t > 10].max() < 0.01  # m, once the start's transient is over
