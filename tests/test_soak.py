"""Soak (issue 6): a long real-time run against the mock robot with latency, jitter and 1 % garbled
replies: no deadline drift, no lost row, no unhandled exception.

The 10-minute run is opt-in (`KHEPERA_SOAK=1 pytest -m soak`); a 24 s run of the same kind is always run.
The circle is used for its length: the analytic reference just goes round again past its 24 s.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from cli_runs import TS, assert_left_stopped, assert_log_complete, track

pytestmark = pytest.mark.realtime

FAULTS = "--latency 5 --jitter 5 --garble 0.01 --seed 7"


def soak(tmp_path: Path, seconds: int) -> None:
    run = track(tmp_path, "soak", "circle", "--duration", str(seconds), mock_args=FAULTS, timeout=seconds + 120)
    assert run.returncode == 0, run.describe()
    assert "Traceback" not in run.stderr and run.stderr.strip() == "", run.describe()
    rows = assert_log_complete(run)
    summary = run.summary
    steps = round(seconds / TS) + 1
    assert len(rows) == summary["steps"] == summary["planned_steps"] == steps  # no lost row
    assert summary["exit"] == "completed" and summary["stopped"] and "traceback" not in summary
    assert summary["deadline_misses"] == 0
    # Garbled replies were met and retried within their step.
    entries = run.mock_entries
    garbled = sum(e.get("fault") == "garble" for e in entries)
    assert garbled > 0 and summary["link"]["retries"] >= garbled - 1  # a garbled first B is just dropped
    assert summary["failed_steps"] <= steps // 100
    # No drift, by the loop's clock: every step starts on its own absolute deadline k Ts.
    late = [float(r["late_ms"]) for r in rows]
    assert max(late) < 50 and max(late[-50:]) < 20 and sum(late[-50:]) / 50 < 10, max(late)
    # ... and by the robot's: the mock saw the last step's read (N - 1) Ts after the first step's.
    reads = [e["t"] for e in entries if e["rx"] == "R"]
    first_step, last_step = reads[1], reads[-1]  # reads[0] is the loop's start, before step 0
    drift = (last_step - first_step) - (steps - 1) * TS
    assert abs(drift) < 0.1, f"{drift * 1000:.1f} ms over {seconds} s"
    assert_left_stopped(entries)
    period = summary["period_ms"]
    print(
        f"soak {seconds} s: {steps} steps, drift {drift * 1000:+.1f} ms, late max {max(late):.1f} ms, "
        f"period p50 {period['p50']:.2f} p99 {period['p99']:.2f} max {period['max']:.2f} ms, "
        f"{garbled} garbled, {summary['link']['retries']} retries, {summary['failed_steps']} failed steps"
    )


def test_a_short_soak(tmp_path: Path) -> None:
    soak(tmp_path, 24)


@pytest.mark.soak
@pytest.mark.skipif(os.environ.get("KHEPERA_SOAK") != "1", reason="10 minutes in real time: set KHEPERA_SOAK=1")
def test_a_ten_minute_soak(tmp_path: Path) -> None:
    soak(tmp_path, 600)
