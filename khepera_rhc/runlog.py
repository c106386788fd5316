"""The run log: one CSV row per control step, flushed as the step ends, and a JSON summary beside it."""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import asdict, dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any

from khepera_rhc.errors import UsageError
from khepera_rhc.results import RunExit, RunSummary, StepStatus


@dataclass
class StepRow:
    k: int
    t: float
    x: float
    y: float
    theta: float
    x_ref: float
    y_ref: float
    error: float
    cmd_left: int
    cmd_right: int
    enc_left: int | None
    enc_right: int | None
    solve_ms: float | None
    period_ms: float | None
    status: str
    demand_left: float | None = None  # speed units the law asked for before any saturation
    demand_right: float | None = None
    clamped: int = 0  # 1 when the final clamp changed a wheel by more than one unit
    late_ms: float = 0.0  # how far after its deadline the step started
    t_sample: float | None = None  # s from the start: when the encoders were sampled (estimated); error's time
    delay_ms: float | None = None  # estimated sense-to-actuate delay: sampling to the command taking effect


COLUMNS = [f.name for f in fields(StepRow)]

# Every row status (docs/interface.md).
STATUS_DOC: dict[StepStatus, str] = {
    StepStatus.ok: "online solve optimal (or a controller without a solver)",
    StepStatus.fallback: "the online solve failed; the offline gain was used",
    StepStatus.sense_fail: "the encoders could not be read within the step; the last command stays on the robot",
    StepStatus.actuate_fail: "the wheel command could not be sent within the step",
    StepStatus.invalid: "a non-finite pose or command appeared; the run stops",
    StepStatus.no_reference: "no fresh streamed reference point: the robot is held stopped",
}


def default_log_path(trajectory: str, controller: str, root: Path = Path("runs")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return root / f"{stamp}-{trajectory}-{controller}.csv"


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(round(value, 9)) if math.isfinite(value) else str(value)
    return str(value)


class RunLog:
    """Opened before the robot moves, so an unwritable location fails first."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.summary_path = self.path.with_suffix(".json")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", newline="", encoding="utf-8")
            # A valid placeholder until the run ends: a run killed outright still leaves parseable JSON.
            self.summary_path.write_text(
                json.dumps({"exit": RunExit.running, "log": str(self.path)}) + "\n", encoding="utf-8"
            )
        except OSError as exc:
            raise UsageError(f"cannot write the run log {self.path}: {exc.strerror or exc}") from None
        self._writer = csv.writer(self._file)
        self._writer.writerow(COLUMNS)
        self._file.flush()
        self.rows = 0

    def write(self, row: StepRow) -> None:
        values = asdict(row)
        self._writer.writerow([_format(values[c]) for c in COLUMNS])
        self._file.flush()  # row by row: a crash or a pulled plug loses at most the step in progress
        self.rows += 1

    def write_summary(self, summary: RunSummary) -> None:
        tmp = self.summary_path.with_suffix(".json.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(summary.to_json())
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.summary_path)

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def read_log(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
