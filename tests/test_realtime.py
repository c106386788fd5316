"""Real-time priority (khepera_rhc/realtime.py): the thread that steps a robot runs at SCHED_FIFO while it
steps, where the system allows it, and gets its own policy back after; where it is not allowed, or with
--no-realtime, the run goes on at normal priority; the summary says which. The mock robot takes it too."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

import khepera_rhc
from khepera_rhc import realtime
from khepera_rhc.controllers import make_controller
from khepera_rhc.params import DEFAULT_ROBOT

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling")


def policy() -> int:
    return os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK


def fifo_permitted() -> bool:
    """Whether this process may raise a thread to SCHED_FIFO (root, or an rtprio limit): tried on a
    thread of its own, so the test's thread is untouched."""
    allowed: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime.PRIORITY))
        except OSError:
            allowed.append(False)
        else:
            allowed.append(True)

    thread = threading.Thread(target=attempt)
    thread.start()
    thread.join()
    return allowed[0]


def recording_controller() -> tuple[Any, list[int]]:
    """fl-pd, noting the scheduling policy of the thread each of its steps runs on."""
    controller = make_controller("fl-pd", DEFAULT_ROBOT)
    seen: list[int] = []
    step = controller.step

    def noting_step(pose: Any, reference: Any) -> Any:
        seen.append(policy())
        return step(pose, reference)

    controller.step = noting_step  # type: ignore[method-assign]
    return controller, seen


def tracked(tmp_path: Path, controller: Any, **options: Any) -> Any:
    return khepera_rhc.track(
        "circle",
        controller=controller,
        port=f"kh4mock://?clock=virtual&log={tmp_path / 'robot.jsonl'}",
        duration=1.5,
        log=tmp_path / "run.csv",
        **options,
    )


@linux_only
def test_the_robot_is_stepped_at_realtime_priority_and_the_thread_gets_its_own_back(tmp_path: Path) -> None:
    if not fifo_permitted():
        pytest.skip("this process may not raise a thread to SCHED_FIFO (not root, no rtprio limit)")
    before = policy()
    controller, seen = recording_controller()
    run = tracked(tmp_path, controller)
    assert run.summary.exit == "completed" and run.summary.priority == f"SCHED_FIFO {realtime.PRIORITY}"
    assert seen and set(seen) == {os.SCHED_FIFO}, seen  # every step, and only while stepping
    assert policy() == before  # the caller's thread (a notebook's) is not left real-time


@linux_only
def test_where_it_is_not_permitted_the_run_goes_on_at_normal_priority_and_says_why(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(*_: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    controller, seen = recording_controller()
    run = tracked(tmp_path, controller)
    assert run.summary.exit == "completed" and run.summary.stopped
    assert (
        run.summary.priority == "normal (real-time priority not permitted: Operation not permitted; see docs/delay.md)"
    )
    assert os.SCHED_FIFO not in seen


def test_no_realtime_keeps_normal_priority_and_a_simulation_never_takes_it(tmp_path: Path) -> None:
    controller, seen = recording_controller()
    run = tracked(tmp_path, controller, realtime=False)
    assert run.summary.priority == "normal (--no-realtime)" and os.SCHED_FIFO not in seen
    controller, seen = recording_controller()
    simulated = khepera_rhc.simulate("circle", controller=controller, duration=1.5, log=tmp_path / "sim.csv")
    assert simulated.summary.priority is None and os.SCHED_FIFO not in seen
    assert "priority" not in simulated.summary.as_dict()  # the JSON summary has no key for it


@linux_only
@pytest.mark.realtime
@pytest.mark.parametrize("flags", [(), ("--no-realtime",)])
def test_the_mock_robot_serves_at_realtime_priority_unless_told_not_to(flags: tuple[str, ...]) -> None:
    if flags == () and not fifo_permitted():
        pytest.skip("this process may not raise a thread to SCHED_FIFO (not root, no rtprio limit)")
    mock = subprocess.Popen(
        [sys.executable, "-P", "-m", "mock_robot", "--pty", *flags], stdout=subprocess.PIPE, text=True
    )
    try:
        assert mock.stdout is not None and mock.stdout.readline().startswith("READY ")
        served = os.sched_getscheduler(mock.pid) & ~os.SCHED_RESET_ON_FORK
        assert served == (os.SCHED_OTHER if flags else os.SCHED_FIFO)
    finally:
        mock.terminate()
        mock.wait(timeout=10)
