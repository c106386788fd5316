"""The console dashboard's map (issue 12): seen in a real terminal (tmux, 80x24) during a `--mock` run,
with braille dots where the reference path is and blank canvas away from it; the numbers alone in a
smaller terminal; and the map and the sparkline as functions.
"""

from __future__ import annotations

import io
import math
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from cli_runs import KHEPERA

from khepera_rhc.observers.telemetry import LiveTelemetry, _square_limits, draw_map, sparkline
from khepera_rhc.params import DEFAULT_ROBOT
from khepera_rhc.trajectories import load_trajectory

BRAILLE = range(0x2801, 0x2900)  # braille patterns with at least one dot


def is_dot(char: str) -> bool:
    return ord(char) in BRAILLE or char == "●"


def canvas(lines: list[str]) -> list[str] | None:
    """The map's interior: the rows between its frame's corners, without the side bars."""
    top = next((i for i, line in enumerate(lines) if line.lstrip().startswith("┌")), None)
    bottom = next((i for i, line in enumerate(lines) if line.lstrip().startswith("└")), None)
    if top is None or bottom is None or bottom <= top:
        return None
    left = lines[top].index("┌")
    right = lines[top].rindex("┐")
    return [line[left + 1 : right].ljust(right - left - 1) for line in lines[top + 1 : bottom]]


def cell(x: float, y: float, limits, width: int, height: int) -> tuple[int, int]:
    (x0, x1), (y0, y1) = limits
    return (
        min(width - 1, int((x - x0) / (x1 - x0) * width)),
        min(height - 1, int((y1 - y) / (y1 - y0) * height)),
    )


def assert_path_drawn(interior: list[str], path: list[tuple[float, float]]) -> None:
    """Every point of the path has a dot in its cell or a neighbour, and the canvas is not all dots."""
    height, width = len(interior), len(interior[0])
    limits = _square_limits(path, width, height)
    near_path = set()
    for x, y in path:
        col, row = cell(x, y, limits, width, height)
        around = [(c, r) for c in range(col - 1, col + 2) for r in range(row - 1, row + 2)]
        around = [(c, r) for c, r in around if 0 <= c < width and 0 <= r < height]
        near_path.update(around)
        assert any(is_dot(interior[r][c]) for c, r in around), (x, y, col, row, "\n".join(interior))
    away = [(c, r) for r in range(height) for c in range(width) if (c, r) not in near_path]
    blank = sum(interior[r][c] == " " for c, r in away)
    assert blank > 0.9 * len(away), "dots far from any path"


def test_the_map_draws_the_path_in_braille() -> None:
    reference = [(float(x), float(y)) for x, y in load_trajectory("eight").path_xy()]
    text = draw_map(reference, [], None, 80, 13)
    lines = re.sub(r"\x1b\[[0-9;]*m", "", text).splitlines()  # without the colours
    interior = canvas(lines)
    assert interior is not None and len(interior) == 11 and len(interior[0]) == 78
    assert_path_drawn(interior, reference)


def test_the_sparkline_scales_to_the_largest_recent_error() -> None:
    assert sparkline([0.0, 0.5, 1.0]) == "▁▅█"
    assert sparkline([2.0] * 40, width=8) == "█" * 8
    assert sparkline([0.0, 0.0]) == "▁▁"
    assert sparkline([math.nan, 1.0]) == "█"


def tmux_capture(tmp_path: Path, size: tuple[int, int], until_rows: int, name: str) -> list[str]:
    """`track eight --mock` in a detached tmux session of `size`; the screen once `until_rows` are logged."""
    log = tmp_path / f"{name}.csv"
    server = f"khepera-map-{name}-{time.monotonic_ns()}"  # a tmux server of its own: its own window size
    # A tmux server started without a terminal exports COLUMNS=80 LINES=24, which rich would believe.
    command = (
        " ".join(
            [
                "env",
                "-u",
                "COLUMNS",
                "-u",
                "LINES",
                *KHEPERA,
                "track",
                "eight",
                "--mock",
                "--duration",
                "6",
                "--log",
                str(log),
            ]
        )
        + "; sleep 30"
    )
    subprocess.run(
        ["tmux", "-L", server, "new-session", "-d", "-x", str(size[0]), "-y", str(size[1]), command], check=True
    )
    try:
        until = time.monotonic() + 30
        while time.monotonic() < until:
            if log.exists() and log.read_text().count("\n") > until_rows:
                break
            time.sleep(0.1)
        time.sleep(0.6)  # one more map refresh after those rows
        screen = subprocess.run(["tmux", "-L", server, "capture-pane", "-p"], capture_output=True, text=True)
        return screen.stdout.splitlines()
    finally:
        subprocess.run(["tmux", "-L", server, "kill-server"], capture_output=True)


needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux not installed (apt-get install tmux)")


@pytest.mark.realtime
@needs_tmux
def test_the_map_in_a_real_80x24_terminal(tmp_path: Path) -> None:
    lines = tmux_capture(tmp_path, (80, 24), 12, "full")
    screen = "\n".join(lines)
    assert "error" in screen and "cmd left" in screen, screen
    interior = canvas(lines)
    assert interior is not None, screen
    assert len(lines) <= 24 and all(len(line) <= 80 for line in lines)
    assert len(interior) >= 10, screen
    # Limits come from the reference alone: the eight's start pose and the robot's first seconds lie inside it.
    reference = [(float(x), float(y)) for x, y in load_trajectory("eight").path_xy()]
    assert_path_drawn(interior, reference)
    assert "●" in "".join(interior), "the robot's marker"


@pytest.mark.realtime
@needs_tmux
def test_a_small_terminal_shows_the_numbers_alone(tmp_path: Path) -> None:
    lines = tmux_capture(tmp_path, (70, 20), 5, "small")
    screen = "\n".join(lines)
    assert "error" in screen and "cmd left" in screen, screen
    assert canvas(lines) is None and not any(is_dot(c) for c in screen), screen


def test_a_streamed_run_shows_an_open_ended_bar_and_the_time_so_far() -> None:
    """The planner ends a streamed run: no total (rich's pulsing bar), no time remaining to the 1 h ceiling."""
    from rich.console import Console

    ts, limit = DEFAULT_ROBOT.sample_time, DEFAULT_ROBOT.max_speed
    console = Console(file=io.StringIO(), width=100, force_terminal=False)
    live = LiveTelemetry("zenoh · rhc", round(3600 / ts) + 1, ts, limit, console=console, streamed=True)
    assert live.progress.tasks[0].total is None
    console.print(live.progress)
    text = console.file.getvalue()
    assert "zenoh · rhc" in text and "3600" not in text and "/" not in text, text
    bounded = LiveTelemetry("eight · rhc", 294, ts, limit, console=Console(file=io.StringIO()))
    assert bounded.progress.tasks[0].total == pytest.approx(293 * ts)
