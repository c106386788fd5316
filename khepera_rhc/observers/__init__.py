"""Who watches a run: the console telemetry (`telemetry`), the Foxglove recorder and server (`recording`),
the Zenoh state publisher (`zenoh_io`). Each is a `RunObserver`: told what the run is at the start
(`RunInfo`), given every step as a frozen `StepEvent` (the logged row, the controller's command, the
run's counts so far), and the summary at the end. An observer never sees the loop's own state.

The control comes first: an observer that raises is switched off for the rest of the run and the
loop goes on; nothing here may block for long (publish, enqueue, return). One exception: an output of
the run (the MCAP recording) that cannot be written raises LogWriteError, and the run stops as it does
when its log cannot be written.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from khepera_rhc.runlog import LogWriteError

if TYPE_CHECKING:
    import numpy as np

    from khepera_rhc.controllers.base import Command
    from khepera_rhc.results import RunSummary
    from khepera_rhc.runlog import StepRow

DEFAULT_NAME = "khepera"  # the robot's name in every key and channel unless --name or a fleet says


@dataclass(frozen=True)
class RunInfo:
    """What an observer may want to know before the first step."""

    name: str
    trajectory: str
    controller: str
    sample_time: float  # s
    max_speed: int  # speed units, the policy limit of the run
    total_steps: int
    reference_path: np.ndarray | None = None  # (N, 2) m, the whole reference when known ahead; None if streamed
    rejected_points: Callable[[], int] | None = None  # a streamed reference: how many points it refused so far
    safe_distance: float | None = None  # m, D_s of a fleet's safety filter when it is on (None: no filter)


@dataclass(frozen=True)
class StepCounts:
    """The run's event counts up to and including this step (the summary's figures, as they stand)."""

    steps: int = 0
    deadline_misses: int = 0
    fallbacks: int = 0
    clamps: int = 0
    violations: int = 0
    failed_steps: int = 0


@dataclass(frozen=True)
class StepEvent:
    """One control step as observers see it: a snapshot, never the loop's own state."""

    row: StepRow  # the CSV row just logged
    last_command: Command | None = None  # the controller's output this step (None when it did not run)
    counts: StepCounts = StepCounts()

    @property
    def ellipsoid_q(self) -> np.ndarray | None:
        """(2, 2) Q_k of the RHC's ellipsoid {xi : xi' Q_k^-1 xi <= 1} this step, when the controller has one."""
        return None if self.last_command is None else self.last_command.ellipsoid_q

    @property
    def ellipsoid_centre(self) -> np.ndarray | None:
        """Where that ellipsoid is centred (m); None: at the row's reference point."""
        return None if self.last_command is None else self.last_command.ellipsoid_centre


class RunObserver:
    """The base of every observer: each method does nothing unless overridden."""

    def on_start(self, info: RunInfo) -> None:
        """Before the first step."""

    def on_step(self, event: StepEvent) -> None:
        """After each logged step; must return quickly."""

    def on_end(self, summary: RunSummary) -> None:
        """Once, with the summary written beside the log."""


class Observers(RunObserver):
    """Fan-out to several observers; one that fails is dropped, and why is kept in `errors`."""

    def __init__(self, observers: Sequence[RunObserver] = ()):
        self._active: list[RunObserver] = list(observers)
        self.errors: list[str] = []

    def _each(self, method: str, arg: object) -> None:
        for observer in list(self._active):
            try:
                getattr(observer, method)(arg)
            except LogWriteError:  # an output of the run (its recording) failed: the run stops, as for its log
                raise
            except Exception as exc:  # noqa: BLE001 - whatever an observer did, the robot comes first
                self._active.remove(observer)
                self.errors.append(f"{type(observer).__name__}: {type(exc).__name__}: {exc}")

    def on_start(self, info: RunInfo) -> None:
        self._each("on_start", info)

    def on_step(self, event: StepEvent) -> None:
        self._each("on_step", event)

    def on_end(self, summary: RunSummary) -> None:
        self._each("on_end", summary)
