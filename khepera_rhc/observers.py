"""Who watches a run: the console telemetry, the state publishers (Zenoh), the recorders (MCAP,
Foxglove). Each is an observer: told what the run is at the start, given every logged row, and the
summary at the end.

The control comes first: an observer that raises is switched off for the rest of the run and the
loop goes on; nothing here may block for long (publish, enqueue, return). One exception: an output of
the run (the MCAP recording) that cannot be written raises LogWriteError, and the run stops as it does
when its log cannot be written.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from khepera_rhc.runlog import LogWriteError

if TYPE_CHECKING:
    import numpy as np

    from khepera_rhc.loop import LoopStats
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


class RunObserver(Protocol):
    def on_start(self, info: RunInfo) -> None: ...
    def on_step(self, row: StepRow, stats: LoopStats) -> None: ...
    def on_end(self, summary: RunSummary) -> None: ...


class Observers:
    """Fan-out to several observers; one that fails is dropped, and why is kept in `errors`."""

    def __init__(self, observers: Sequence[RunObserver] = ()):
        self._active: list[RunObserver] = list(observers)
        self.errors: list[str] = []

    def _each(self, method: str, *args: Any) -> None:
        for observer in list(self._active):
            try:
                getattr(observer, method)(*args)
            except LogWriteError:  # an output of the run (its recording) failed: the run stops, as for its log
                raise
            except Exception as exc:  # noqa: BLE001 - whatever an observer did, the robot comes first
                self._active.remove(observer)
                self.errors.append(f"{type(observer).__name__}: {type(exc).__name__}: {exc}")

    def on_start(self, info: RunInfo) -> None:
        self._each("on_start", info)

    def on_step(self, row: StepRow, stats: LoopStats) -> None:
        self._each("on_step", row, stats)

    def on_end(self, summary: RunSummary) -> None:
        self._each("on_end", summary)

    __call__ = on_step  # usable wherever the loop takes an on_step callback
