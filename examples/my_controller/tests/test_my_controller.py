"""The example controller tracks the paper's circle within the wheel limits, on the ideal robot."""

import khepera_rhc


def test_pointb_tracks_the_circle_within_the_limit(tmp_path):
    run = khepera_rhc.simulate("circle", controller="pointb", robot="paper", log=tmp_path / "circle.csv")
    assert run.summary.exit == "completed"
    assert abs(run.cmd_left).max() <= run.summary.robot["max_speed"]
    settled = run.t > 10.0  # s: after the start's transient the error stays small
    assert run.error[settled].max() < 0.02  # m
