"""Helpers of the ROS 2 tests (tests/test_ros2_*.py): a private network namespace for each test that opens
DDS or Zenoh (`in_netns`), and the CLI in a subprocess.

DDS discovery and Zenoh's defaults could reach the network: such a test runs inside `unshare -n` with only
the loopback up, re-executed there by `in_netns`; where that is not permitted it is skipped, saying why.
"""

from __future__ import annotations

import csv
import functools
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli_runs import KHEPERA, Run

ROOT = Path(__file__).resolve().parents[1]
NETNS = "KHEPERA_RHC_TEST_NETNS"  # set inside the namespace: the test body runs there


@functools.cache
def _unshare_problem() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip is not installed"
    done = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, text=True)
    if done.returncode != 0:
        return f"unshare -n is not permitted here ({done.stderr.strip()[:120]}); it needs root or user namespaces"
    return None


def in_netns(test):
    """Run the test body in a private network namespace with only the loopback up: this pytest re-runs
    the one test there, and fails with its output if it failed."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        if os.environ.get(NETNS) == "1":
            return test(*args, **kwargs)
        problem = _unshare_problem()
        if problem:
            pytest.skip(f"the ROS 2 tests run in a private network namespace: {problem}")
        node = os.environ["PYTEST_CURRENT_TEST"].rsplit(" ", 1)[0]
        # os._exit once pytest is done: Cyclone DDS's listener threads may call into an interpreter that is
        # finalizing (a segfault after the test passed); the process has nothing left to flush by then.
        body = f"import os, sys, pytest; code = pytest.main({['-n', '0', '-q', '-p', 'no:cacheprovider', node]!r}); "
        body += "sys.stdout.flush(); sys.stderr.flush(); os._exit(int(code))"
        inner = f"ip link set lo up && exec {shlex.quote(sys.executable)} -c {shlex.quote(body)}"
        done = subprocess.run(
            ["unshare", "-n", "sh", "-c", inner],
            cwd=ROOT,
            env={**os.environ, NETNS: "1"},
            capture_output=True,
            text=True,
            timeout=230,  # under pytest-timeout's 240 s: this failure, with the output, rather than a kill
        )
        assert done.returncode == 0, f"in the network namespace:\n{done.stdout[-8000:]}\n{done.stderr[-3000:]}"

    return wrapper


LOADED_DEAD_TIME = "3"  # s: a mock starved by a loaded machine is not what these tests are about


def khepera(workdir: Path, name: str, *args: str) -> tuple[subprocess.Popen[str], Path]:
    log = workdir / f"{name}.csv"
    argv = [*KHEPERA, *args, "--no-live", "--log", str(log)]
    if args[0] == "track":
        argv += ["--dead-time", LOADED_DEAD_TIME]
    process = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=workdir)
    return process, log


def finish(process: subprocess.Popen[str], log: Path, timeout: float = 90.0) -> Run:
    started = time.monotonic()
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
    return Run(
        list(map(str, process.args)),
        process.returncode,
        out,
        err,
        time.monotonic() - started,
        log,
        log.with_suffix(".mock.jsonl"),
    )


def rows_of(log: Path) -> list[dict[str, str]]:
    with open(log, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def yaw(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def eight(t: float) -> tuple[float, float]:  # as tests/zenoh_planner.py
    return 0.6 * math.sin(t / 3.5), 0.6 * math.sin(t / 7)
