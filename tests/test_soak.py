"""Soak (issue 6): a long real-time run against the mock robot with latency, jitter and 1 % garbled
replies: no deadline drift, no lost row, no unhandled exception.

The 10-minute run is opt-in (`KHEPERA_SOAK=1 pytest -m soak`); a 24 s run of the same kind is always run,
alongside the other real-time runs of test_e2e.py (the checks are in cli_runs.py).
The circle is used for its length: the analytic reference just goes round again past its 24 s.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from cli_runs import check_soak, soak_run

pytestmark = pytest.mark.realtime


@pytest.mark.soak
@pytest.mark.skipif(os.environ.get("KHEPERA_SOAK") != "1", reason="10 minutes in real time: set KHEPERA_SOAK=1")
def test_a_ten_minute_soak(tmp_path: Path) -> None:
    check_soak(soak_run(tmp_path, 600), 600)
