"""What a newcomer reads in the first hour (issue 23): the end of a run names its files and, after a
--mock run, the true pose's indices; a streamed run that got no point says so instead of IAE 0.000;
compare's wheel column says what it counts; the example fleet file's own command ends."""

from __future__ import annotations

import socket
import subprocess
import tomllib
from pathlib import Path

import pytest
from cli_runs import KHEPERA, track

ROOT = Path(__file__).parents[1]


@pytest.mark.realtime
def test_a_mock_run_ends_with_the_true_pose_and_names_its_summary_and_mock_log(tmp_path: Path) -> None:
    run = track(tmp_path, "first", "circle", "--controller", "fl-pd", "--duration", "1")
    assert run.returncode == 0, run.describe()
    tail = run.stdout.splitlines()[-3:]
    assert tail[0].startswith("completed: 7 steps, IAE "), tail
    assert tail[1].startswith("true pose (mock): IAE "), tail
    assert tail[2] == f"log: {run.log} (summary {run.log.with_suffix('.json')}, mock log {run.mock_log})", tail


def test_a_streamed_run_without_a_point_says_no_referenced_step(tmp_path: Path) -> None:
    pytest.importorskip("zenoh")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = [*KHEPERA, "simulate", "zenoh", "--start", "0.5,0,1.5708", "--controller", "fl-pd", "--duration", "1"]
    argv += ["--zenoh-listen", f"tcp/127.0.0.1:{port}", "--log", str(tmp_path / "s.csv"), "--no-live"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "no referenced step" in done.stdout and "IAE" not in done.stdout.splitlines()[-2], done.stdout
    assert "nan" not in done.stdout.lower(), done.stdout


def test_compares_wheel_column_names_what_it_counts() -> None:
    from khepera_rhc.experiments.render import markdown_table, rich_table

    row = {"controller": "rhc", "label": "rhc", "ours": None, "paper": None, "max_abs_cmd": 17, "violations": 3}
    row["status"] = "completed"
    header = markdown_table("I", [row]).splitlines()[2]
    assert "steps asked beyond the limit" in header and "violations" not in header
    columns = [str(c.header) for c in rich_table("I", [row]).columns]
    assert "viol." not in columns and "asked\n>limit" in columns


def test_the_example_fleets_end_by_themselves_or_say_how() -> None:
    """examples/fleet.toml's own command waited an hour for a planner nobody started."""
    plain = tomllib.loads((ROOT / "examples" / "fleet.toml").read_text())
    assert all(robot["trajectory"] != "zenoh" for robot in plain["robot"])
    streamed = (ROOT / "examples" / "fleet-streamed.toml").read_text()
    assert "lemniscate_planner.py --name k3" in streamed and "--zenoh" in streamed
