"""The fixed-rate control loop: read encoders, odometry, controller, send speeds, log; on a schedule.

Deadlines are absolute (start + k Ts on a monotonic clock) so timing errors do not accumulate, and the
loop sleeps between steps. Whatever ends the run (last step, error, Ctrl-C, SIGTERM, lost link), the
robot is sent D,0,0 while the link answers and the summary is written.
"""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, cast

import numpy as np

from drivers.device import Clock, WallClock
from drivers.errors import LinkTooSlowError, ReplyError, ReplyTimeout
from drivers.protocol import clamp_speed
from khepera_rhc.compensation import LinkTiming, WheelModel, shape
from khepera_rhc.controllers.base import Command, Controller
from khepera_rhc.metrics import percentiles, tracking_indices
from khepera_rhc.odometry import Odometry
from khepera_rhc.params import RobotParams
from khepera_rhc.reference import ReferenceSource, ReferenceWindow
from khepera_rhc.results import RunExit, RunSummary, StepStatus
from khepera_rhc.runlog import LogWriteError, RunLog, StepRow
from khepera_rhc.schedule import LinkSchedule, pipelined, smallest_workable_ts

ROUND_TRIP_PROBES = 5  # B requests timed at connect
STOP_BUDGET = 1.0  # s of retries for the final D,0,0: a stalled robot costs ~3 timeouts, a flaky one many tries


class Device(Protocol):
    def read_encoders(self, deadline: float | None = None) -> tuple[int, int]: ...
    def set_speeds(self, left: int, right: int, deadline: float | None = None) -> tuple[int, int]: ...
    def stop(self, deadline: float | None = None) -> None: ...


class PipelinedDevice(Device, Protocol):
    """A device on the one-round-trip schedule (schedule.py): a command's `d` is collected later."""

    def send_speeds(self, left: int, right: int) -> tuple[int, int]: ...
    def confirm_speeds(self, until: float) -> float | None: ...


def link_errors() -> tuple[type[BaseException], ...]:
    """What a failing link raises: the driver's own errors (it wraps OSError from the port in LinkError).
    A failed log write or a closed stdout is not a link fault and must not be reported as one."""
    from drivers.errors import KheperaError

    return (KheperaError,)


@dataclass
class LoopStats:
    total_steps: int
    steps: int = 0
    index_origin: float = 0.0  # s, where the indices' time starts: the first step with a reference
    deadline_misses: int = 0
    fallbacks: int = 0
    clamps: int = 0
    violations: int = 0
    failed_steps: int = 0
    max_abs_cmd: int = 0
    exit: RunExit = RunExit.running
    stopped: bool = False  # the robot acknowledged the final D,0,0
    commanded: bool = False  # a wheel command was ever sent (so the robot may have moved)
    error: str | None = None
    traceback: str | None = None
    t: list[float] = field(default_factory=list)  # the steps' t_sample: the indices integrate over it
    delay_ms: list[float] = field(default_factory=list)
    round_trip_ms: float | None = None  # measured at connect
    errors: list[float] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    period_ms: list[float] = field(default_factory=list)
    last_row: StepRow | None = None
    last_command: Command | None = None  # the controller's output this step (None if it did not run): for observers


class RemoteStop(Exception):
    """A stop asked for over the network (Zenoh `khepera/NAME/cmd`): the run ends as `remote-stop`."""


class InvalidCommand(Exception):
    """A non-finite pose, reference or command: nothing unchecked is ever sent."""


class LinkTooSlow(Exception):
    """One round trip and the step's computation do not fit in Ts: refused before anything moves."""


def too_slow_message(ts: float, round_trip: float, how: str) -> str:
    """The connect check's refusal, naming a Ts that would work."""
    needed = smallest_workable_ts(round_trip)
    workable = f"{math.ceil(needed * 1000) / 1000:.3f} s" if needed < 1e6 else "none: the link never answers in time"
    return (
        f"link too slow for Ts = {ts:g} s: round trip {round_trip * 1000:.1f} ms ({how}); the smallest workable Ts "
        f"is {workable} ([robot] sample_time in --config)"
    )


# Inside a step, a numeric overflow or an invalid operation (inf - inf, 0 * inf) anywhere upstream of
# the command raises instead of warning, and stops the run like a NaN would; underflow is harmless.
FLOAT_ERRORS: dict[str, Any] = {"over": "raise", "invalid": "raise", "divide": "raise", "under": "ignore"}


def checked(window: ReferenceWindow) -> ReferenceWindow:
    for name in ("position", "velocity", "acceleration", "heading", "speed", "turn_rate"):
        if not np.all(np.isfinite(getattr(window, name))):
            raise InvalidCommand(f"non-finite reference {name} at t = {window.t[0]:g} s")
    return window


def checked_point(point: np.ndarray, t: float) -> np.ndarray:
    if not np.all(np.isfinite(point)):
        raise InvalidCommand(f"non-finite reference position at t = {t:g} s")
    return point


def _invalid_reason(exc: Exception) -> str:
    if isinstance(exc, InvalidCommand):
        return str(exc)
    return f"numeric overflow or invalid value upstream of the command ({exc})"


def start_controller(controller: Controller, source: ReferenceSource, start_pose) -> None:
    """The controller's offline stage at the start pose and r(0); a failure here is bad input."""
    from khepera_rhc.errors import UsageError

    try:
        with np.errstate(**FLOAT_ERRORS):
            window = checked(source.window(0, controller.horizon))
            controller.start(np.array(start_pose, dtype=float), window)
    except (InvalidCommand, FloatingPointError, OverflowError) as exc:
        raise UsageError(f"cannot start controller {controller.name}: {_invalid_reason(exc)}") from None


def to_wheel_units(robot: RobotParams, wheels_rad_s: np.ndarray) -> tuple[float, float]:
    """[w_R, w_L] rad/s -> (left, right) speed units, the firmware's order."""
    return robot.to_units(float(wheels_rad_s[1])), robot.to_units(float(wheels_rad_s[0]))


def clamp_units(value: float, limit: int) -> int:
    if not math.isfinite(value):
        raise InvalidCommand(f"non-finite wheel command {value}")
    return clamp_speed(int(round(value)), limit)


@dataclass
class LoopConfig:
    steps: int
    start_pose: tuple[float, float, float]
    dead_time: float = 1.0  # s without a good reply before the link counts as lost
    compensate: bool = True  # predict the pose and the reference to the actuation instant; shape for the lag
    stop_requested: Callable[[], bool] = lambda: False  # polled at step boundaries (Ctrl-C, SIGTERM)
    remote_stop: Callable[[], bool] = lambda: False  # polled at step boundaries: a stop over Zenoh
    after_sense: Callable[[int], None] | None = None  # told step k has read its encoders (a fleet's gate)


def run_loop(
    device: Device,
    controller: Controller,
    source: ReferenceSource,
    robot: RobotParams,
    config: LoopConfig,
    log: RunLog,
    clock: Clock | None = None,
    on_step: Callable[[StepRow, LoopStats], None] | None = None,
) -> LoopStats:
    """Run the steps; returns the stats with `exit` set ("interrupted" for Ctrl-C and SIGTERM)."""
    return ControlLoop(device, controller, source, robot, config, log, clock or WallClock(), on_step).run()


class ControlLoop:
    """One robot's run in three parts, so that a fleet can step several robots on one clock:
    `begin()` (the first encoder read, the odometry, r(0)), `step(k, deadline)` for k = 0, 1, ...,
    and `finish()` (D,0,0 while the link answers). `run()` is the single robot's schedule.

    `begin` and `step` never raise for what ends a run: they record it in `stats.exit` and return
    False, so one robot's failure cannot stop the others' steps.
    """

    def __init__(self, device, controller, source, robot, config, log, clock, on_step):
        self.device: Device = device
        self.controller: Controller = controller
        self.source: ReferenceSource = source
        self.robot: RobotParams = robot
        self.config: LoopConfig = config
        self.log: RunLog = log
        self.clock: Clock = clock
        self.on_step = on_step
        self.link_errors = link_errors()
        self.stats = LoopStats(total_steps=config.steps)
        self.sent = (0, 0)  # the last command the robot acknowledged
        self.previous_start: float | None = None
        self.ended = False  # begin or a step recorded why the run ended
        self.finished = False  # the final D,0,0 has been tried
        self.timing = LinkTiming()
        self.wheels = WheelModel(robot, robot.motor_lag)
        self.round_trip = 0.0  # s, measured at connect
        self.schedule = LinkSchedule(robot.sample_time, pipelined(device))
        self.written = (0, 0)  # the last command written (acknowledged or not): the step's keep-alive
        self.last_sampled = 0.0  # when the encoders behind the odometry pose were sampled (loop clock)
        self.start = 0.0  # step 0's deadline: t = 0 of the log

    def run(self) -> LoopStats:
        """Steps at start + k Ts until the last step or whatever ends the run; the robot is stopped."""
        try:
            if self.begin():
                # Step 0's R leaves now, the lead before its deadline, as every later step's does.
                start = self.clock.monotonic() + self.schedule.lead
                k = 0
                while self.step(k, start + k * self.robot.sample_time):
                    k += 1
        finally:
            stats = self.finish()
        return stats

    def begin(self) -> bool:
        """The controller has been started (its offline stage) by the caller, before connecting."""

        def begin() -> bool:
            self._check_stop_request()
            self._check_round_trip()
            # Retried for up to the dead time, as a read in the loop would be: one glitch must not end a run.
            counts = self.device.read_encoders(deadline=self.clock.monotonic() + self.config.dead_time)
            self.odometry = Odometry(self.robot, self.config.start_pose, counts)
            with np.errstate(**FLOAT_ERRORS):
                window = self.source.window(0, self.controller.horizon)  # None: a stream with no point yet
                self.start_window = None if window is None else checked(window)
            return True

        return self._guarded(begin)

    def step(self, k: int, deadline: float) -> bool:
        """Step k, due at `deadline` (a clock instant; the step waits for it). False once the run ended."""
        return self._guarded(lambda: self._step_at(k, deadline))

    def finish(self) -> LoopStats:
        """D,0,0 (once) while the link answers; the stats, `exit` as the steps left it."""
        if not self.finished:
            self.finished = True
            self.stats.stopped = stop_robot(self.device, clock=self.clock)
        return self.stats

    def _guarded(self, action: Callable[[], bool]) -> bool:
        if self.ended:
            return False
        stats = self.stats
        try:
            if action():
                return True
        except KeyboardInterrupt:
            stats.exit = RunExit.interrupted
        except RemoteStop:
            stats.exit = RunExit.remote_stop
        except (InvalidCommand, FloatingPointError, OverflowError) as exc:  # also at the start, before step 0
            stats.exit, stats.error = RunExit.invalid_command, _invalid_reason(exc)
        except self.link_errors as exc:
            slow = isinstance(exc, LinkTooSlowError)  # the robot answers, too late for any Ts that works
            stats.exit, stats.error = (RunExit.link_too_slow if slow else RunExit.link_lost), str(exc)
        except LogWriteError as exc:  # disk full, I/O error: the log has kept every whole row
            stats.exit, stats.error = RunExit.error, str(exc)
        except LinkTooSlow as exc:
            stats.exit, stats.error = RunExit.link_too_slow, str(exc)
        except Exception as exc:  # noqa: BLE001 - a robot must stop whatever broke; the CLI shows one line
            stats.exit, stats.error = RunExit.error, f"{type(exc).__name__}: {exc}"
            stats.traceback = traceback.format_exc()
        self.ended = True
        return False

    def _check_stop_request(self) -> None:
        if self.config.stop_requested():
            raise KeyboardInterrupt
        if self.config.remote_stop():
            raise RemoteStop

    def _step_at(self, k: int, deadline: float) -> bool:
        if k == 0:
            # Sensing and actuation each need good replies: encoders that answer while every wheel command
            # fails would otherwise leave the robot on its last command for the whole run.
            self.last_sensed = self.last_actuated = deadline
            self.start = self.last_sampled = deadline
            self.wheels.advance(deadline)
        wake = self.schedule.sense_at(deadline)  # the step's R leaves ahead of its deadline (schedule.py)
        asleep = self.clock.monotonic() < wake
        self.clock.sleep_until(wake)
        self._check_stop_request()
        if getattr(self.source, "ended", False):  # a streamed reference said {"end": true}
            self.stats.exit = RunExit.completed
            return False
        step_start = self.clock.monotonic()
        if asleep:  # how late the operating system woke us: the R must leave that much earlier
            self.schedule.observe_wake(step_start - wake)
        row = self._step(k, deadline, step_start, self.previous_start)
        self.previous_start = step_start
        self.log.write(row)
        _record(self.stats, row)
        if self.on_step is not None:  # an Observers fan-out (run, fleet): it drops a failing observer itself
            self.on_step(row, self.stats)
        if row.status == StepStatus.invalid:
            raise InvalidCommand(self.stats.error or "non-finite value")
        now = self.clock.monotonic()
        stale = max(now - self.last_sensed, now - self.last_actuated)
        if row.status == StepStatus.overrun and stale > self.config.dead_time:
            # The link answered; the time went into computing the command.
            self.stats.exit = RunExit.overrun
            self.stats.error = (
                f"controller {self.controller.name} overran the step: {row.solve_ms or 0:.0f} ms for one "
                f"command (Ts = {self.robot.sample_time * 1000:.0f} ms), none sent for {self.config.dead_time:g} s; "
                "use a faster controller or a shorter horizon"
            )
            return False
        for what, last in (("encoder reading", self.last_sensed), ("wheel command", self.last_actuated)):
            if now - last > self.config.dead_time:
                self.stats.exit = RunExit.link_lost
                self.stats.error = f"no {what} acknowledged by the robot for {self.config.dead_time:g} s"
                return False
        if k + 1 >= self.config.steps:
            self.stats.exit = RunExit.completed
            return False
        return True

    def _check_round_trip(self) -> None:
        """A few B requests: when a read, the computation and a command cannot fit in Ts, stop now.

        Strict request/reply costs two round trips per step; on a slower link every step would fail.
        Devices without `version` (test doubles) are not probed.
        """
        probe = getattr(self.device, "version", None)
        if probe is None:
            return
        ts = self.robot.sample_time
        configured = getattr(self.device, "nominal_round_trip", None)  # a simulated link says what it is
        if configured is not None and smallest_workable_ts(configured) > ts:
            raise LinkTooSlow(too_slow_message(ts, configured, "the simulated link's 2 x latency + jitter"))
        trips = []
        for _ in range(ROUND_TRIP_PROBES):
            sent = self.clock.monotonic()
            probe(deadline=sent + self.config.dead_time)
            trips.append(self.clock.monotonic() - sent)
        self.round_trip = self.schedule.round_trip = float(np.median(trips))
        self.stats.round_trip_ms = self.round_trip * 1000
        if smallest_workable_ts(self.round_trip) > ts:
            raise LinkTooSlow(too_slow_message(ts, self.round_trip, f"median of {ROUND_TRIP_PROBES} B requests"))

    def _step(self, k: int, deadline: float, step_start: float, previous_start: float | None) -> StepRow:
        stats, robot, limit = self.stats, self.robot, self.robot.max_speed
        delay_ms: float | None = None
        # Retries of a request end within its share of the step, so a stalled read still leaves time
        # to send the command, and the step ends before the next one is due.
        schedule = self.schedule
        sense_by = schedule.sense_by(deadline)
        actuate_by = schedule.actuate_by(deadline)
        status: str = StepStatus.ok
        enc: tuple[int, int] | None = None
        t_command: float | None = None
        asked = self.clock.monotonic()
        fetch = getattr(self.device, "fetch_encoders", None)  # the serial driver: read with a d in flight
        try:
            enc = fetch(sense_by) if fetch is not None else self.device.read_encoders(deadline=sense_by)
            self.last_sensed = replied = self.clock.monotonic()
            reading = getattr(self.device, "last_reading", None) if fetch is not None else None
            if reading is not None:
                asked, replied = reading  # the answered attempt's own times
            schedule.observe_reading(asked, replied)
            sampled = self.last_sampled = self.timing.served_at(asked, replied)
        except self.link_errors:
            status = StepStatus.sense_fail  # the robot keeps its last command; odometry catches up next read
            replied = self.clock.monotonic()
            # The row's pose is still the last reading's: its time too, so a missed reading is no error
            # sample (a stale pose against a newer reference) and adds nothing to the indices.
            sampled = self.last_sampled
        if self.config.after_sense is not None:
            self.config.after_sense(k)
        pose = self.odometry.update(enc) if enc is not None else self.odometry.pose
        actuation = schedule.actuation_time(deadline, replied, self.timing.gap, self.timing.one_way)
        ref = np.full(2, math.nan)  # until the window is known to be finite
        solve_ms, clamped = None, 0
        demand: tuple[float | None, float | None] = (None, None)
        target: tuple[int, int] | None = None  # set once a command has passed every check
        stats.last_command = None
        try:
            with np.errstate(**FLOAT_ERRORS):
                # The window is computed every step, so Experiment 2's differences see every point. With
                # compensation a known trajectory's starts at the actuation instant (step 0's was checked
                # before the start); a streamed one knows only its current point.
                offset = actuation - deadline if self.config.compensate else 0.0
                window = self.start_window if k == 0 else self._window(k, offset)
                if window is None:  # a streamed reference with no fresh point: hold the robot stopped
                    status, wanted, target = StepStatus.no_reference, (0.0, 0.0), (0, 0)
                else:
                    window = checked(window)
                    ref = self._reference_at(sampled - self.start, window)
                if status == StepStatus.ok and window is not None:
                    if not np.all(np.isfinite(pose)):
                        raise InvalidCommand(f"non-finite pose estimate {pose.tolist()}")
                    tick = time.perf_counter()
                    seen, wheels_then = pose, None
                    if self.config.compensate:
                        seen, wheels_then = self.wheels.predict(pose, sampled, actuation)
                        if not np.all(np.isfinite(seen)):
                            raise InvalidCommand(f"non-finite predicted pose {seen.tolist()}")
                    command = stats.last_command = self.controller.step(seen.copy(), window)
                    solve_ms = (time.perf_counter() - tick) * 1000
                    status = command.status
                    wanted = to_wheel_units(robot, command.wheels)
                    demand = to_wheel_units(robot, command.demand)
                    if wheels_then is not None and robot.motor_lag > 0:
                        # The law asks for the mean speed over the step; through the lag that needs more.
                        lag, ts = robot.motor_lag, robot.sample_time
                        wanted = (shape(wanted[0], wheels_then[0], lag, ts), shape(wanted[1], wheels_then[1], lag, ts))
                    target = (clamp_units(wanted[0], limit), clamp_units(wanted[1], limit))
        except (InvalidCommand, FloatingPointError, OverflowError) as exc:
            status, stats.error = StepStatus.invalid, _invalid_reason(exc)
        else:
            if target is not None:
                clamped = int(any(abs(round(w) - c) > 1 for w, c in zip(wanted, target)))
                stats.clamps += clamped
                stats.violations += any(d is not None and math.isfinite(d) and abs(d) > limit + 0.5 for d in demand)
                stats.fallbacks += status == StepStatus.fallback
                computed = self.clock.monotonic()
                schedule.observe_compute(computed - replied)
                if schedule.pipelined:
                    self.clock.sleep_until(deadline)  # the command leaves on the deadline
                written = self.clock.monotonic()
                if written >= actuate_by:
                    status = StepStatus.overrun  # the computation used up the command's slot: not the link's fault
                else:
                    stats.commanded = True  # from here the robot may have received it, acknowledged or not
                    self.timing.observe_gap(computed - replied)
                    t_command = written - self.start
                    try:
                        delay_ms = self._actuate(target, written, sampled, actuate_by, deadline)
                    except self.link_errors as exc:
                        status = StepStatus.actuate_fail
                        if isinstance(exc, ReplyTimeout):
                            # On a delayed link a timeout is mostly a late acknowledgement of a command the
                            # robot did carry out: predict with it (the log's cmd columns stay acknowledged-only).
                            self.wheels.commanded(written + self.timing.one_way, target)
        if status == StepStatus.sense_fail and schedule.pipelined:
            self._keep_alive(deadline)
        stats.failed_steps += status in (StepStatus.sense_fail, StepStatus.actuate_fail)
        stats.max_abs_cmd = max(stats.max_abs_cmd, abs(self.sent[0]), abs(self.sent[1]))
        # A miss: this step's work ran into the next step's slot.
        stats.deadline_misses += self.clock.monotonic() > deadline + robot.sample_time
        with np.errstate(all="ignore"):  # an invalid step is logged as it is, inf and nan included
            error = float(np.hypot(*(ref - pose[:2])))
        return StepRow(
            k=k,
            t=k * robot.sample_time,
            x=float(pose[0]),
            y=float(pose[1]),
            theta=float(pose[2]),
            x_ref=float(ref[0]),
            y_ref=float(ref[1]),
            error=error,
            cmd_left=self.sent[0],
            cmd_right=self.sent[1],
            enc_left=None if enc is None else enc[0],
            enc_right=None if enc is None else enc[1],
            solve_ms=solve_ms,
            period_ms=None if previous_start is None else (step_start - previous_start) * 1000,
            status=status,
            demand_left=demand[0],
            demand_right=demand[1],
            clamped=clamped,
            late_ms=max(0.0, step_start - self.schedule.sense_at(deadline)) * 1000,
            t_sample=sampled - self.start,
            delay_ms=delay_ms,
            t_command=t_command,
        )

    def _actuate(
        self, target: tuple[int, int], written: float, sampled: float, actuate_by: float, deadline: float
    ) -> float | None:
        """Write the step's command (and, on the one-round-trip schedule, wait for its `d` until the next
        step's R is due); the estimated sense-to-actuate delay, ms. Raises the link's error."""
        if not self.schedule.pipelined:
            self.sent = self.written = self.device.set_speeds(*target, deadline=actuate_by)
            acked: float | None = self.clock.monotonic()
        else:
            self._settle_command()
            self.schedule.command_written = self.clock.monotonic()
            self.written = cast(PipelinedDevice, self.device).send_speeds(*target)
            acked = cast(PipelinedDevice, self.device).confirm_speeds(self.schedule.confirm_by(deadline))
        if acked is None:  # its d is still on the way: it arrives during the next step's read
            effect = written + self.timing.one_way
            self.wheels.commanded(effect, self.written)
            self.sent = self.written
            return (effect - sampled) * 1000
        self.sent = self.written
        self.last_actuated = acked
        effect = self.timing.served_at(written, acked)
        self.wheels.commanded(effect, self.sent)
        return (effect - sampled) * 1000

    def _settle_command(self) -> None:
        """The previous command's `d`, if it came in after its step: the dead time counts from it."""
        try:
            acked = cast(PipelinedDevice, self.device).confirm_speeds(self.clock.monotonic())
        except ReplyError:  # none in flight, or its d came back bad: the next command replaces it anyway
            return
        if acked is not None:
            self.last_actuated = max(self.last_actuated, acked)

    def _keep_alive(self, deadline: float) -> None:
        """A step without a reading sends the command in force again, on its deadline: the request after
        a lost R that resolves it (its reply proves the R lost), so the next step can read again."""
        self.clock.sleep_until(deadline)
        try:
            self._settle_command()
            self.schedule.command_written = self.clock.monotonic()
            cast(PipelinedDevice, self.device).send_speeds(*self.written)
        except self.link_errors:
            pass  # the previous command is still unconfirmed: that one does the same

    def _window(self, k: int, offset: float) -> ReferenceWindow | None:
        if offset and hasattr(self.source, "position_at"):  # a known trajectory: its window can be shifted
            return self.source.window(k, self.controller.horizon, offset)
        return self.source.window(k, self.controller.horizon)

    def _reference_at(self, t: float, window: ReferenceWindow) -> np.ndarray:
        """r at the sampling instant: the error measures the pose against the reference of its own moment."""
        position_at = getattr(self.source, "position_at", None)
        if position_at is None:  # a streamed reference knows only its current point
            return window.current
        return checked_point(position_at(t), t)


def stop_robot(device: Device, budget: float = STOP_BUDGET, clock: Clock | None = None) -> bool:
    """D,0,0, retried as fresh requests for `budget` seconds; True if the robot acknowledged it.

    Retries run on time, not on a count: `$` and garbled replies come back within a millisecond, and a
    few instant failures in a row must not give up on a robot that is still moving.
    """
    now = (clock or WallClock()).monotonic  # the driver's deadlines are instants of the loop's clock
    until = now() + budget
    while True:
        try:
            device.stop(deadline=until)
            return True
        except KeyboardInterrupt:
            pass  # a Ctrl-C now must not leave the robot moving: try again
        except Exception:  # noqa: BLE001 - the link is gone (nothing more to try) or the time is up
            return False
        if now() >= until:
            return False


def _record(stats: LoopStats, row: StepRow) -> None:
    stats.steps += 1
    if row.status != StepStatus.no_reference:  # a robot held for want of a streamed point tracks nothing
        if not stats.t:
            stats.index_origin = row.t  # k Ts of the first step with a reference: 0 unless a stream began late
        stats.t.append(row.t if row.t_sample is None else row.t_sample)
        stats.errors.append(row.error)
    if row.delay_ms is not None:
        stats.delay_ms.append(row.delay_ms)
    if row.solve_ms is not None:
        stats.solve_ms.append(row.solve_ms)
    if row.period_ms is not None:
        stats.period_ms.append(row.period_ms)
    stats.last_row = row


def summarize(stats: LoopStats, **context: Any) -> RunSummary:
    """The loop's figures of a run beside `context` (what the run was: RunSummary's first fields)."""
    p50, p99, pmax = percentiles(stats.period_ms, 50, 99, 100)
    s50, s99, smax = percentiles(stats.solve_ms, 50, 99, 100)
    d50, d99 = percentiles(stats.delay_ms, 50, 99)
    with np.errstate(all="ignore"):  # the indices of a run that blew up are inf: say so, quietly
        # Timed from the first step with a reference (k = 0 unless a stream started late), so the
        # wait for a planner does not weight the initial error in ITAE and ITSE.
        metrics = tracking_indices(np.asarray(stats.t) - stats.index_origin, stats.errors)
    return RunSummary(
        **context,
        steps=stats.steps,
        planned_steps=stats.total_steps,
        metrics=metrics,
        max_abs_cmd=stats.max_abs_cmd,
        deadline_misses=stats.deadline_misses,
        fallbacks=stats.fallbacks,
        clamps=stats.clamps,
        violations=stats.violations,
        failed_steps=stats.failed_steps,
        period_ms={"p50": p50, "p99": p99, "max": pmax},
        solve_ms={"median": s50, "p99": s99, "max": smax},
        delay={"p50": d50, "p99": d99},
        round_trip_ms=stats.round_trip_ms,
        exit=stats.exit,
        stopped=stats.stopped,
        error=stats.error,
        traceback=stats.traceback,
    )
