"""Delay-compensated control (issue 14, section 3): pure maths, no I/O.

Over a link with a delay each way the encoders are sampled some time after the loop asks for them, and a
new command takes effect some time after the loop sends it. Per step the loop sees when it wrote each
request and when its reply arrived; from those:

- `LinkTiming` estimates the one-way delay (half the median of the recent round trips: robust to a retried
  request) and so when the robot served each request, and when the command being computed will take effect;
- `WheelModel` keeps the commands sent with the instants they took effect, and integrates them (through a
  first-order motor lag when one is known) to predict the pose at the actuation instant from the pose the
  encoders gave at their sampling instant;
- `shape` turns the mean wheel speed a law asks for over the next step into the command that, through the
  lag, gives that mean.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Iterable, Iterator

import numpy as np

from khepera_rhc.odometry import arc_step
from khepera_rhc.params import RobotParams

KEPT = 15  # recent round trips and compute gaps the medians are taken over
LAG_STEP = 0.002  # s: pose integration step while a wheel's speed is changing


def lag_response(v0: float, command: float, tau: float, dt: float) -> tuple[float, float]:
    """(speed after dt, distance covered over dt) of a first-order lag dv/dt = (command - v) / tau from v0."""
    if tau <= 0:
        return command, command * dt
    decay = math.exp(-dt / tau)
    return command + (v0 - command) * decay, command * dt + (v0 - command) * tau * (1.0 - decay)


def lag_mean_weight(tau: float, span: float) -> float:
    """a in: mean speed over `span` after a step from v0 to u = (1 - a) u + a v0."""
    if tau <= 0:
        return 0.0
    return tau / span * (1.0 - math.exp(-span / tau))


def shape(mean_wanted: float, v0: float, tau: float, span: float) -> float:
    """The command whose lagged response from v0 has `mean_wanted` as its mean over `span` (no limit)."""
    a = lag_mean_weight(tau, span)
    return (mean_wanted - a * v0) / (1.0 - a)


class LinkTiming:
    """Smoothed estimates of the link's one-way delay and of the loop's compute gap, from what it sees."""

    def __init__(self, kept: int = KEPT) -> None:
        self._round_trips: deque[float] = deque(maxlen=kept)
        self._gaps: deque[float] = deque(maxlen=kept)

    @property
    def one_way(self) -> float:
        """s: half the median recent round trip (0 before any)."""
        return statistics.median(self._round_trips) / 2 if self._round_trips else 0.0

    @property
    def gap(self) -> float:
        """s: median time from an encoder reply to writing the step's command."""
        return statistics.median(self._gaps) if self._gaps else 0.0

    def served_at(self, written: float, replied: float) -> float:
        """When the robot served a request written at `written` whose reply arrived at `replied`.

        The reply's arrival less the smoothed one-way delay, never before the request was written: a
        request retried after a lost reply was served by its last attempt, close to the reply.
        """
        self._round_trips.append(max(0.0, replied - written))
        return min(replied, max(written, replied - self.one_way))

    def observe_gap(self, gap: float) -> None:
        self._gaps.append(max(0.0, gap))

    def actuation_time(self, sensed_reply: float) -> float:
        """When a command computed after an encoder reply at `sensed_reply` is expected to take effect."""
        return sensed_reply + self.gap + self.one_way


class WheelModel:
    """The wheels' speeds as the PC knows them: each command from when it took effect, through a lag.

    Speeds and commands are (left, right) in speed units; time is the loop's clock.
    """

    def __init__(self, robot: RobotParams, tau: float = 0.0) -> None:
        self.robot = robot
        self.tau = tau
        self.time: float | None = None  # the model's state below is at this instant
        self.speeds = np.zeros(2)
        self.command = np.zeros(2)  # the command in force at self.time
        self._pending: list[tuple[float, np.ndarray]] = []  # later commands, by time of effect

    def commanded(self, effect_time: float, command: Iterable[float]) -> None:
        self._pending.append((effect_time, np.array(list(command), dtype=float)))
        self._pending.sort(key=lambda item: item[0])

    def _pieces(
        self, start: float, end: float, pending: list[tuple[float, np.ndarray]], command: np.ndarray
    ) -> Iterator[tuple[float, np.ndarray]]:
        """(duration, command) pieces of [start, end] with the command switching at its effect times."""
        t = start
        for effect, next_command in pending:
            if effect >= end:
                break
            if effect > t:
                yield effect - t, command
                t = effect
            command = next_command
        if end > t:
            yield end - t, command

    def _run(
        self, speeds: np.ndarray, command: np.ndarray, start: float, end: float, pose: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Integrate the speeds (and a pose, if given) from start to end; returns (speeds, command, pose)."""
        speeds = speeds.copy()
        pending = [item for item in self._pending if item[0] > start]
        for item in self._pending:  # effects at or before `start` are in force from it
            if item[0] <= start:
                command = item[1]
        metres_per_unit = self.robot.speed_unit
        rim_scale = np.array(self.robot.rim_scale)  # 1.0 for equal wheels
        for duration, piece_command in self._pieces(start, end, pending, command):
            command = piece_command
            lagging = self.tau > 0 and not np.allclose(speeds, command, rtol=0.0, atol=1e-9)
            count = max(1, math.ceil(duration / LAG_STEP)) if lagging else 1
            h = duration / count
            for _ in range(count):
                travel = np.zeros(2)
                for wheel in range(2):
                    speeds[wheel], travel[wheel] = lag_response(speeds[wheel], command[wheel], self.tau, h)
                if pose is not None:
                    left, right = travel * metres_per_unit * rim_scale
                    pose = arc_step(pose, left, right, self.robot.wheel_distance)
        return speeds, command, pose

    def advance(self, t: float) -> None:
        """Move the model's state to t, dropping the commands now in force."""
        if self.time is None:
            self.time = t
        if t <= self.time:
            return
        self.speeds, self.command, _ = self._run(self.speeds, self.command, self.time, t, None)
        self._pending = [item for item in self._pending if item[0] > t]
        self.time = t

    def predict(self, pose: np.ndarray, sampled: float, actuated: float) -> tuple[np.ndarray, np.ndarray]:
        """(pose at `actuated`, wheel speeds then) from the pose the encoders gave at `sampled`."""
        self.advance(sampled)
        assert self.time is not None
        start = max(sampled, self.time)
        speeds, _, predicted = self._run(self.speeds, self.command, start, max(start, actuated), pose.copy())
        assert predicted is not None  # a pose in, a pose out
        return predicted, speeds
