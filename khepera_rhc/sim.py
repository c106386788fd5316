"""The ideal in-process robot of `simulate` (interface.md): integer speed-unit commands held constant,
exact unicycle arcs, int32 encoder counts. It offers the device methods the loop uses."""

from __future__ import annotations

import numpy as np

from drivers.protocol import FIRMWARE_MAX_SPEED, clamp_speed, wrap_int32
from khepera_rhc.odometry import arc_step
from khepera_rhc.params import RobotParams


class SimClock:
    """Simulated time: sleeping jumps to the deadline at once."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep_until(self, deadline: float) -> None:
        self.now = max(self.now, deadline)


class IdealRobot:
    """A perfect Khepera IV: wheels reach the commanded speed at once; the pose is the true pose."""

    def __init__(self, robot: RobotParams, start_pose, clock: SimClock, max_speed: int | None = None):
        self.robot = robot
        self.clock = clock
        self.max_speed = min(max_speed or robot.max_speed, FIRMWARE_MAX_SPEED)
        self.pose = np.array(start_pose, dtype=float)
        self._travel = np.zeros(2)  # left, right wheel travel in pulses (float, truncated when read)
        self._speeds = (0, 0)
        self._last = clock.monotonic()
        self.commands: list[tuple[int, int]] = []

    def _advance(self) -> None:
        now = self.clock.monotonic()
        dt = now - self._last
        self._last = now
        if dt <= 0:
            return
        left, right = (s * self.robot.speed_unit * dt for s in self._speeds)
        self.pose = arc_step(self.pose, left, right, self.robot.wheel_distance)
        self._travel += np.array([left, right]) / self.robot.metres_per_pulse

    def reset_encoders(self) -> None:
        self._advance()
        self._travel[:] = 0.0

    def read_encoders(self, deadline: float | None = None) -> tuple[int, int]:
        self._advance()
        left, right = (wrap_int32(int(np.floor(v))) for v in self._travel)
        return left, right

    def set_speeds(self, left: int, right: int, deadline: float | None = None) -> tuple[int, int]:
        self._advance()
        sent = (clamp_speed(int(left), self.max_speed), clamp_speed(int(right), self.max_speed))
        self._speeds = sent
        self.commands.append(sent)
        return sent

    def stop(self, deadline: float | None = None) -> None:
        self.set_speeds(0, 0)

    def close(self) -> None:
        pass
