"""Shared fixtures and switches of the test suite.

- `realtime` marks tests that run in real time (a pseudo-terminal, a subprocess, a robot): they run by
  default; `pytest -m "not realtime"` leaves them out for a quick pass.
- `KHEPERA_PORT=/dev/rfcomm0` runs the hardware-safe tests (`hardware` marker) against a real robot;
  without it they are skipped.
"""

from __future__ import annotations

import os

import pytest

HARDWARE_ENV = "KHEPERA_PORT"


@pytest.fixture
def hardware_port() -> str:
    """The real robot's port from KHEPERA_PORT; the test is skipped without one."""
    port = os.environ.get(HARDWARE_ENV, "")
    if not port:
        pytest.skip(f"no robot: set {HARDWARE_ENV}=/dev/rfcomm0 to run the hardware-safe tests")
    return port


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # A robot test also runs in real time: selecting by `realtime` must never leave the robot out silently.
    for item in items:
        if item.get_closest_marker("hardware"):
            item.add_marker(pytest.mark.realtime)
