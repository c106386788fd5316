"""Whole runs through the CLI against the in-process mock robot (`--port kh4mock://?clock=virtual`):
the installed `khepera-rhc track` in a subprocess, the driver, the mock's own server, on a virtual clock,
so a 44 s run takes the time its computation takes. Checked as test_e2e.py checks the pty runs.
"""

from __future__ import annotations

import math
from pathlib import Path

from cli_runs import assert_log_complete, speeds, track, wheel_commands
from conftest import kh4mock_url

from khepera_rhc.params import DEFAULT_ROBOT
from khepera_rhc.run import RunOptions, prepare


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
