"""Shared fixtures and switches of the test suite.

- `realtime` marks tests that run in real time (a pseudo-terminal, a subprocess, a robot): they run by
  default; `pytest -m "not realtime"` leaves them out for a quick pass.
- `kh4mock` opens the driver on the mock robot in this process (`kh4mock://`, mock_robot's own server
  and faults) on a virtual clock: driver, fault and loop tests without a subprocess or real-time waits.
- `KHEPERA_PORT=/dev/rfcomm0` runs the hardware-safe tests (`hardware` marker) against a real robot;
  without it they are skipped.
- `-n 0` runs the suite in this one process (pytest-xdist off), for a debugger or `-s`.
"""

from __future__ import annotations

import compileall
import json
import os
import signal
import subprocess
import sys
import urllib.parse
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.device import Khepera4
from khepera_rhc import link
from khepera_rhc.interrupts import STOP_SIGNALS, interrupts
from khepera_rhc.params import DEFAULT_ROBOT

HARDWARE_ENV = "KHEPERA_PORT"


@pytest.fixture
def hardware_port() -> str:
    """The real robot's port from KHEPERA_PORT; the test is skipped without one."""
    port = os.environ.get(HARDWARE_ENV, "")
    if not port:
        pytest.skip(f"no robot: set {HARDWARE_ENV}=/dev/rfcomm0 to run the hardware-safe tests")
    return port


@pytest.fixture(autouse=True)
def stop_signals_given_back() -> Iterator[None]:
    """Each test starts with the stop-signal handlers the session had. The CLI takes SIGINT, SIGTERM and
    SIGHUP for good (its process only exits after a run), so a test that runs it in this process would
    otherwise leave them ignored for every later test."""
    handlers = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    yield
    interrupts.restore()
    for sig, handler in handlers.items():
        signal.signal(sig, handler)


# pytest rewrites the asserts of each test module and of Hypothesis in every pytest process (the workers,
# the ROS 2 tests' own in their network namespaces: 3.5 s of CPU each); keep what it rewrote, and let these
# processes keep their imports' bytecode, even where PYTHONDONTWRITEBYTECODE is set. The processes the tests
# start keep the environment as it is: they only read the bytecode `compile_the_sources` wrote.
sys.dont_write_bytecode = False

# Property tests: on CI (a fresh clone, CI=true) Hypothesis draws the same examples every run, so a rare
# counterexample is found by a developer's run, where its seed is printed and kept, not by a submission's.
from hypothesis import settings as hypothesis_settings  # noqa: E402

hypothesis_settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    hypothesis_settings.load_profile("ci")


# The suite runs on 4 pytest-xdist workers (pyproject.toml: -n 4 --dist loadscope), two per core: much of
# the time goes to real-time runs that sleep between steps. Each module is one unit of work, handed out in
# collection order, so the modules that take longest are collected first (per-module totals of
# `pytest --junitxml`, summed by file: 20-160 s each on the shared machine); the rest keep their order after
# them. The first four mostly wait, so that test_e2e.py's runs at once (its signals, then the soak) start
# beside no busy module; the ones that start many `khepera-rhc` processes come next.
LONGEST_FIRST = (
    "test_ros2_zenoh_bag.py",
    "test_ros2_dds.py",
    "test_ros2_streams.py",
    "test_e2e.py",
    "test_exits.py",
    "test_fleet_safety_runs.py",
    "test_delay.py",
    "test_compare_report.py",
    "test_recording.py",
    "test_watchdog.py",
    "test_plugins.py",
    "test_inputs.py",
    "test_fleet_safety.py",
    "test_zenoh.py",
    "test_mock_robot.py",
    "test_contracts.py",
    "test_calibrate.py",
    "test_fleet.py",
    "test_competitors.py",
    "test_zenoh_security.py",
    "test_lifecycle.py",
    "test_startup.py",
    "test_kh4mock_runs.py",
)


def pytest_configure(config: pytest.Config) -> None:
    if not hasattr(config, "workerinput"):  # this process, not a pytest-xdist worker, before they start
        compile_the_sources()
        prepare_solver_cache()


# The sources every `khepera-rhc` and `mock-robot` process of the suite imports (the example plugin too).
SOURCES = ("khepera_rhc", "drivers", "mock_robot", "examples/my_controller/my_controller")


def compile_the_sources() -> None:
    """Write their bytecode (`__pycache__`, git-ignored) once, first: where PYTHONDONTWRITEBYTECODE is set,
    each of the suite's few hundred processes would otherwise compile them again (0.1 s of CPU each). Where
    it is not, a process the tests start under a file-size limit (test_exits.py, test_recording.py) would
    otherwise be the first to write a module's bytecode, cut short, and break every later import of it."""
    root = Path(__file__).resolve().parent.parent
    for source in SOURCES:
        compileall.compile_dir(root / source, quiet=2)


def prepare_solver_cache() -> None:
    """Compile the ipm solver into numba's cache once, first (`python -m khepera_rhc.solver_cache`, as the
    quick start does): on a fresh clone every worker and every `khepera-rhc` it starts would otherwise
    find the cache cold and compile it at the same time, 10 s of CPU each."""
    from khepera_rhc.controllers.rhc import numba_available

    if not numba_available():
        return
    from khepera_rhc.controllers import ipm

    if not ipm.cache_is_ready():
        # not check=True: if it fails, the tests that use the solver say how, one by one
        subprocess.run([sys.executable, "-m", "khepera_rhc.solver_cache"], check=False, stdout=subprocess.DEVNULL)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # A robot test also runs in real time: selecting by `realtime` must never leave the robot out silently.
    for item in items:
        if item.get_closest_marker("hardware"):
            item.add_marker(pytest.mark.realtime)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the order within a module stays


# --- the mock robot in-process: kh4mock:// on a virtual clock --------------------------------

link.enable_mock_urls()  # pyserial finds mock_robot.protocol_kh4mock for kh4mock:// ports


def kh4mock_url(log: Path | None = None, clock: str = "virtual", **options: object) -> str:
    """`kh4mock://?clock=virtual&log=LOG&OPTION=VALUE...` (mock-robot's long options, `_` for `-`)."""
    query: dict[str, object] = {"clock": clock, **options}
    if log is not None:
        query["log"] = str(log)
    return "kh4mock://?" + urllib.parse.urlencode(query)


def mock_entries(log: Path) -> list[dict[str, Any]]:
    """The mock's request log: one {"t", "rx", "tx", "pose"[, "fault"]} per request."""
    return [json.loads(line) for line in log.read_text().splitlines()]


@pytest.fixture
def kh4mock(tmp_path: Path) -> Iterator[Callable[..., Khepera4]]:
    """Open a Khepera4 on an in-process mock robot with a virtual clock, logging to tmp_path/mock.jsonl:
    `kh4mock(latency=5, seed=3, timeout=0.3)`; each device is closed (without a stop) at the end."""
    opened: list[Khepera4] = []

    def open_device(timeout: float = 0.3, max_speed: int = DEFAULT_ROBOT.max_speed, **options: object) -> Khepera4:
        device = Khepera4.open(kh4mock_url(tmp_path / "mock.jsonl", **options), max_speed=max_speed, timeout=timeout)
        opened.append(device)
        return device

    yield open_device
    for device in opened:
        device.close(stop=False)
