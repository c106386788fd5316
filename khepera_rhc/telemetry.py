"""Live console telemetry: a rich panel redrawn a few times a second on its own thread, or plain
periodic lines when stdout is not a terminal (or with --no-live)."""

from __future__ import annotations

import sys
import threading
from typing import Any, TextIO

from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from khepera_rhc.loop import LoopStats
from khepera_rhc.runlog import StepRow


def _bar(value: float, limit: float, width: int = 20) -> str:
    filled = int(round(min(abs(value) / limit, 1.0) * width)) if limit else 0
    return "█" * filled + "·" * (width - filled)


class _QuietStream:
    """A terminal stream whose failures (EIO once the terminal is gone: a closed ssh session, a killed
    tmux) end the display silently instead of raising, in the loop's thread or in rich's own."""

    def __init__(self, stream: TextIO):
        self._stream = stream
        self.broken = False

    def write(self, text: str) -> int:
        if not self.broken:
            try:
                return self._stream.write(text)
            except OSError:
                self.broken = True
        return len(text)

    def flush(self) -> None:
        if not self.broken:
            try:
                self._stream.flush()
            except OSError:
                self.broken = True

    def __getattr__(self, name: str):  # isatty, fileno, encoding: rich asks the real stream
        return getattr(self._stream, name)


class LiveTelemetry:
    """Shares the latest row with a rich Live display; the loop never waits for the terminal."""

    def __init__(
        self, title: str, total_steps: int, sample_time: float, max_speed: int, console: Console | None = None
    ):
        self.title = title
        self.max_speed = max_speed
        self.sample_time = sample_time
        self._lock = threading.Lock()
        self._row: StepRow | None = None
        self._stats: LoopStats | None = None
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:.1f}/{task.total:.1f} s"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        self.task = self.progress.add_task(title, total=(total_steps - 1) * sample_time)
        console = console or Console(file=_QuietStream(sys.stdout))  # type: ignore[arg-type]
        self.live = Live(self._render(), console=console, refresh_per_second=4, get_renderable=self._render)

    def __enter__(self) -> LiveTelemetry:
        self.live.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self.live.__exit__(*exc)
        except OSError:  # the terminal is gone: nothing to restore on it
            pass

    def __call__(self, row: StepRow, stats: LoopStats) -> None:
        with self._lock:
            self._row, self._stats = row, stats
        self.progress.update(self.task, completed=row.t)

    def _render(self) -> Group:
        with self._lock:
            row, stats = self._row, self._stats
        table = Table.grid(padding=(0, 2))
        table.add_column(style="bold cyan", justify="right")
        table.add_column()
        if row is None or stats is None:
            table.add_row("status", "starting…")
            return Group(table, self.progress)
        table.add_row("pose", f"x {row.x:+.3f} m  y {row.y:+.3f} m  θ {row.theta:+.3f} rad")
        table.add_row("reference", f"x {row.x_ref:+.3f} m  y {row.y_ref:+.3f} m")
        table.add_row("error", f"{row.error * 1000:7.1f} mm")
        for side, value in (("left", row.cmd_left), ("right", row.cmd_right)):
            table.add_row(f"cmd {side}", f"{value:+5d} / {self.max_speed}  {_bar(value, self.max_speed)}")
        solve = "-" if row.solve_ms is None else f"{row.solve_ms:6.2f} ms"
        table.add_row("solve", solve)
        period = (
            "-"
            if row.period_ms is None
            else f"{row.period_ms:7.2f} ms (jitter {row.period_ms - self.sample_time * 1000:+.2f})"
        )
        table.add_row("period", period)
        table.add_row(
            "events",
            f"misses {stats.deadline_misses}  fallbacks {stats.fallbacks}  clamps {stats.clamps}  "
            f"failed steps {stats.failed_steps}  status {row.status}",
        )
        return Group(table, self.progress)


class PlainTelemetry:
    """One line about once a second: readable in a log file or a CI transcript."""

    def __init__(
        self,
        title: str,
        total_steps: int,
        sample_time: float,
        max_speed: int,
        stream: TextIO | None = None,
        every_s: float = 1.0,
    ):
        self.stream = stream or sys.stdout
        self.every = max(1, int(round(every_s / sample_time)))
        self.total = total_steps
        # Printed with the first step, so a run refused before it starts shows only its error.
        self.header: str | None = f"{title}: {total_steps} steps of {sample_time * 1000:.0f} ms"

    def __enter__(self) -> PlainTelemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def __call__(self, row: StepRow, stats: LoopStats) -> None:
        if self.header is not None:
            print(self.header, file=self.stream, flush=True)
            self.header = None
        if row.k % self.every and row.k != self.total - 1:
            return
        solve = "-" if row.solve_ms is None else f"{row.solve_ms:.2f}"
        print(
            f"t={row.t:6.2f}s k={row.k:4d} pose=({row.x:+.3f},{row.y:+.3f},{row.theta:+.2f}) "
            f"ref=({row.x_ref:+.3f},{row.y_ref:+.3f}) err={row.error * 1000:6.1f}mm "
            f"cmd=({row.cmd_left:+4d},{row.cmd_right:+4d}) solve={solve}ms "
            f"misses={stats.deadline_misses} fallbacks={stats.fallbacks} {row.status}",
            file=self.stream,
            flush=True,
        )


def make_telemetry(live: bool | None, title: str, total_steps: int, sample_time: float, max_speed: int):
    if live is None:
        live = sys.stdout.isatty()
    cls = LiveTelemetry if live else PlainTelemetry
    return cls(title, total_steps, sample_time, max_speed)
