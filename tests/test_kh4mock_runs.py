"""Whole runs through the CLI against the in-process mock robot (`--port kh4mock://?clock=virtual`):
the installed `khepera-rhc track` in a subprocess, the driver, the mock's own server, on a virtual clock,
so a 44 s run takes the time its computation takes. Checked as test_e2e.py checks the pty runs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from cli_runs import TS, assert_log_complete, speeds, track, wheel_commands
from conftest import kh4mock_url, mock_entries

from khepera_rhc.errors import RunFailed
from khepera_rhc.params import DEFAULT_ROBOT
from khepera_rhc.run import RunMode, RunOptions, execute, prepare


def test_the_full_eight_on_the_mock(tmp_path: Path) -> None:
    # In-process mock on a virtual clock: the whole CLI and serial stack, the mock's own server, in
    # the time the computation takes (the real-time schedule is checked by the soak and latency runs).
    start = prepare(RunOptions("eight", log=tmp_path / "unused.csv")).start_pose  # the robot is put there
    url = kh4mock_url(log=tmp_path / "eight.mock.jsonl", start=",".join(map(repr, start)))
    run = track(tmp_path, "eight", "eight", "--port", url)
    assert run.returncode == 0, run.describe()
    rows = assert_log_complete(run)
    summary = run.summary
    assert len(rows) == summary["steps"] == summary["planned_steps"] == 294
    assert summary["exit"] == "completed" and summary["port"] == url and summary["stopped"]
    assert all(r["status"] in ("ok", "fallback") for r in rows)
    entries = run.mock_entries
    commands = wheel_commands(entries)
    assert len(commands) >= 294 and all(e["tx"] == "d" for e in commands)
    assert max(abs(v) for e in commands for v in speeds(e)) <= DEFAULT_ROBOT.max_speed
    assert commands[-1]["rx"] == "D,0,0" and entries[-1]["rx"] == "D,0,0"
    # Odometry against the true pose: the last row's estimate is from the last encoder read.
    last, truth = rows[-1], [e for e in entries if e["rx"] == "R"][-1]["pose"]
    gap_mm = math.hypot(float(last["x"]) - truth[0], float(last["y"]) - truth[1]) * 1000
    assert gap_mm < 1.0, f"odometry {gap_mm:.3f} mm from the true pose"
    assert abs(float(last["theta"]) - truth[2]) < 1e-3
    # On the port's clock: every step started on its own deadline, none ran into the next.
    assert summary["deadline_misses"] == 0
    assert max(float(r["late_ms"]) for r in rows) < 50
    assert "completed: 294 steps" in run.stdout


# --- the loop against the mock's faults, in-process (execute on a kh4mock:// port) ------------


def run_in_process(tmp_path: Path, mock: dict[str, object], trajectory: str = "circle", duration: float = 4.0) -> dict:
    """`track` TRAJECTORY on kh4mock:// with the mock options `mock`; the summary it wrote, failed or not."""
    log = tmp_path / "run.csv"
    start = prepare(RunOptions(trajectory, log=tmp_path / "unused.csv")).start_pose
    url = kh4mock_url(log=tmp_path / "run.mock.jsonl", start=",".join(map(repr, start)), **mock)
    options = RunOptions(trajectory, duration=duration, log=log, mode=RunMode.track, port=url)
    try:
        execute(prepare(options))
    except RunFailed:
        pass
    return json.loads(log.with_suffix(".json").read_text())


def test_a_stalled_robot_is_given_up_after_the_dead_time(tmp_path: Path) -> None:
    summary = run_in_process(tmp_path, {"stall_after_requests": 25}, duration=20.0)
    assert summary["exit"] == "link-lost" and not summary["stopped"]
    entries = mock_entries(tmp_path / "run.mock.jsonl")
    stalled = [e for e in entries if e.get("fault") == "stall"]
    assert len(entries) - len(stalled) == 25 and stalled[-1]["rx"] == "D,0,0"  # it tried to stop
    give_up = stalled[-1]["t"] - stalled[0]["t"]  # on the mock's (virtual) clock
    assert 1.0 <= give_up < 3.0, give_up  # the 1 s dead time, then the final D,0,0's retries


@pytest.mark.parametrize("fault", [{"drop_after_requests": 25}, {"drop_after_seconds": 2}])
def test_a_dropped_link_ends_the_run_with_link_lost(tmp_path: Path, fault: dict[str, object]) -> None:
    summary = run_in_process(tmp_path, fault, duration=20.0)
    assert summary["exit"] == "link-lost" and not summary["stopped"]
    assert 0 < summary["steps"] < 12 / TS
    assert "link lost" in summary["error"] or "no " in summary["error"]


@pytest.mark.parametrize(
    "fault", [{"garble": 0.1, "seed": 1}, {"truncate": 0.1, "seed": 2}, {"error_rate": 0.2, "seed": 3}]
)
def test_bad_replies_are_retried_and_the_run_completes(tmp_path: Path, fault: dict[str, object]) -> None:
    summary = run_in_process(tmp_path, fault)
    assert summary["exit"] == "completed" and summary["stopped"]
    faults = [e for e in mock_entries(tmp_path / "run.mock.jsonl") if e.get("fault")]
    assert faults and summary["link"]["errors"] >= len(faults) - 1  # a damaged first B is absorbed at connect
    assert summary["failed_steps"] < summary["steps"] / 2


def test_latency_and_jitter_keep_the_schedule_on_the_ports_clock(tmp_path: Path) -> None:
    summary = run_in_process(tmp_path, {"latency": 10, "jitter": 10, "seed": 4})
    assert summary["exit"] == "completed" and summary["failed_steps"] == 0 and summary["deadline_misses"] == 0
    period = summary["period_ms"]
    assert 149 < period["p50"] < 151 and period["max"] < 200, period
