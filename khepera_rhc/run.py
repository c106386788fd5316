"""One tracking run from options to summary: the glue between the CLI and the loop."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import os
import shlex
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from khepera_rhc.errors import Interrupted, RunFailed, UsageError
from khepera_rhc.interrupts import interrupts, signal_name
from khepera_rhc.observers import DEFAULT_NAME, Observers, RunInfo, RunObserver
from khepera_rhc.params import FIRMWARE_MAX_SPEED, ROBOT_BOUNDS, Config, load_config
from khepera_rhc.results import RunExit, RunMode, RunSummary
from khepera_rhc.runlog import RunLog, check_log_target, default_log_path, summary_path_of
from khepera_rhc.trajectories import DEFAULT_WORKSPACE, Trajectory, check_reachable, load_trajectory, parse_pose


@dataclass
class RunOptions:
    trajectory: str
    controller: str = "rhc"
    robot: str = "khepera4"
    config: Path | None = None
    start: str | None = None
    duration: float | None = None
    max_speed: int | None = None  # None: the preset's or the config file's limit (RobotParams' by default)
    log: Path | None = None
    experiment: int = 1
    mode: RunMode = RunMode.simulate  # simulate: the ideal robot; track: a robot over the serial stack
    port: str | None = None  # with track: the serial device or URL (ignored with mock)
    mock: bool = False
    dead_time: float = 1.0
    mock_args: tuple[str, ...] = ()
    name: str = DEFAULT_NAME  # the robot's name in published keys and recorded channels
    overwrite: bool = False  # replace an existing log (refused otherwise)
    workspace: float = DEFAULT_WORKSPACE  # m: the reference must stay this close to the start
    compensate: bool = True  # delay-compensated control (a no-op on a delay-free, lag-free robot)
    latency_ms: float = 0.0  # simulate only: one-way link delay each way
    jitter_ms: float = 0.0  # simulate only: U(0, jitter) added to each direction
    motor_lag: float = 0.0  # simulate only: the simulated motors' first-order lag, s
    zenoh: bool = False  # a Zenoh session: state out, remote stop in (implied by the trajectory `zenoh`)
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    reference_timeout: float = 0.5  # s without a fresh streamed point before the robot is held stopped


STREAMED = "zenoh"  # the trajectory argument of a reference streamed on khepera/NAME/reference
STREAMED_DURATION = 3600.0  # s: a streamed run's length unless --duration, {"end": true} or a stop ends it
MAX_DELAY_MS = 60_000.0  # simulate --latency/--jitter: as the mock's own cap
MAX_DURATION = 86_400.0  # s, a day: any run's cap, so that what a run keeps in memory stays bounded


@dataclass
class Prepared:
    options: RunOptions
    config: Config
    trajectory: Trajectory
    start_pose: tuple[float, float, float]
    steps: int
    log_path: Path

    @property
    def streamed(self) -> bool:
        return self.options.trajectory == STREAMED

    @property
    def uses_zenoh(self) -> bool:
        return self.options.zenoh or self.streamed


def prepare(options: RunOptions) -> Prepared:
    """Validate every input before anything moves; raises UsageError with one clear line."""
    if options.mode == RunMode.track and options.port is None and not options.mock:
        raise UsageError("a track run needs --port or --mock")
    if options.mode == RunMode.simulate and (options.port is not None or options.mock):
        raise UsageError("a simulated run drives the ideal robot: --port and --mock belong to track")
    if options.experiment not in (1, 2):
        raise UsageError(f"--experiment must be 1 or 2, got {options.experiment}")
    if options.trajectory == STREAMED:
        trajectory = _streamed_trajectory(options)
    else:
        trajectory = load_trajectory(options.trajectory)
    from khepera_rhc.controllers import REGISTRY, check_sections  # the registry imports no controller module

    config = load_config(options.robot, options.config, options.max_speed, known_controllers=REGISTRY)
    check_sections(config.controllers)
    if options.start is not None:
        start_pose = _start_heading_wrapped(parse_pose(options.start))
    elif trajectory.start_pose is not None:
        start_pose = _start_heading_wrapped(trajectory.start_pose)
    else:
        raise UsageError(
            f"trajectory {options.trajectory} sets no start pose: pass --start x,y,theta "
            "or add a line '# start: x,y,theta' to the file"
        )
    duration = trajectory.duration if options.duration is None else options.duration
    if not (math.isfinite(duration) and duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {duration}")
    if duration > MAX_DURATION:
        raise UsageError(
            f"--duration {duration:g} s is over the cap of {MAX_DURATION:g} s (a day) for one run"
            if options.duration is not None
            else f"trajectory {trajectory.name} lasts {duration:g} s, over the cap of {MAX_DURATION:g} s (a day) "
            "for one run (times in s?); pass --duration S to run its first S seconds"
        )
    if not (math.isfinite(options.dead_time) and options.dead_time > 0):
        raise UsageError(f"--dead-time must be a positive number of seconds, got {options.dead_time}")
    if not (math.isfinite(options.workspace) and options.workspace > 0):
        raise UsageError(f"--workspace must be a positive number of metres, got {options.workspace}")
    _check_mock_args(options)
    _check_mock_url(options)
    _check_zenoh(options)
    for value, flag, unit, top in (
        (options.latency_ms, "--latency", "ms", MAX_DELAY_MS),
        (options.jitter_ms, "--jitter", "ms", MAX_DELAY_MS),
        (options.motor_lag, "--motor-lag", "s", ROBOT_BOUNDS["motor_lag"][1]),
    ):
        if not (math.isfinite(value) and 0 <= value <= top):
            raise UsageError(f"{flag} must be a number from 0 to {top:g} ({unit}), got {value}")
        if value and options.mode == RunMode.track:
            raise UsageError(f"{flag} is for simulate; on the mock use --mock-args '{flag} ...'")
        if value and flag != "--motor-lag" and options.trajectory == STREAMED:
            raise UsageError(f"{flag} needs the simulated clock; a streamed reference runs in real time")
    ts = config.robot.sample_time
    steps = int(math.floor(duration / ts + 1e-9)) + 1
    top_speed = FIRMWARE_MAX_SPEED * config.robot.speed_unit  # m/s: both wheels at the motors' ceiling
    if options.trajectory != STREAMED:  # streamed points are checked as they arrive
        check_reachable(trajectory, start_pose, options.workspace, top_speed)
    log_path = _log_path(options, trajectory)
    return Prepared(options, config, trajectory, start_pose, steps, log_path)


def _log_path(options: RunOptions, trajectory: Trajectory) -> Path:
    """The log's path, checked: a .csv path, never one of the run's inputs, never an existing file
    unless --overwrite; the default path is made unique instead."""
    if options.log is None:
        log_path = default_log_path(trajectory.name, options.controller)
        stem, number = log_path.stem, 1
        while any(p.exists() for p in _outputs(log_path, options)):
            number += 1
            log_path = log_path.with_name(f"{stem}-{number}.csv")
        return log_path
    log_path = Path(options.log)
    if summary_path_of(log_path) == log_path:
        raise UsageError(
            f"--log {log_path}: the JSON summary is written beside the log as <stem>.json; give a .csv path"
        )
    inputs = [Path(options.trajectory)] if options.trajectory not in ("eight", "circle", STREAMED) else []
    inputs += [options.config] if options.config is not None else []
    for output in _outputs(log_path, options):
        for given in inputs:
            if _same_file(output, given):
                raise UsageError(f"--log {log_path} would write {output}, which is an input of this run ({given})")
    check_log_target(log_path, options.overwrite)
    if options.mock:
        mock_log = log_path.with_suffix(".mock.jsonl")
        if os.path.lexists(mock_log) and not (options.overwrite and mock_log.is_file()):
            raise UsageError(f"--log {log_path}: {mock_log} exists; pass --overwrite to replace it")
    return log_path


def _outputs(log_path: Path, options: RunOptions) -> list[Path]:
    return [log_path, summary_path_of(log_path), *([log_path.with_suffix(".mock.jsonl")] if options.mock else [])]


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def _streamed_trajectory(options: RunOptions) -> Trajectory:
    """A stand-in that names the run and gives it a length; the points come over Zenoh."""
    if options.start is None:
        raise UsageError("the trajectory zenoh (streamed on khepera/NAME/reference) needs --start x,y,theta")

    def no_samples(times):
        raise RuntimeError("a streamed reference has no samples ahead of time")

    return Trajectory(STREAMED, STREAMED_DURATION, None, no_samples)


def _check_zenoh(options: RunOptions) -> None:
    if not (math.isfinite(options.reference_timeout) and options.reference_timeout > 0):
        raise UsageError(f"--reference-timeout must be a positive number of seconds, got {options.reference_timeout}")
    if (options.zenoh_connect or options.zenoh_listen) and not (options.zenoh or options.trajectory == STREAMED):
        raise UsageError("--zenoh-connect and --zenoh-listen need --zenoh (or the trajectory zenoh)")
    if options.zenoh or options.trajectory == STREAMED:
        from khepera_rhc.zenoh_io import check_endpoint, check_name

        check_name(options.name)
        for endpoint in (*options.zenoh_connect, *options.zenoh_listen):
            check_endpoint(endpoint)


def make_source(prepared: Prepared) -> Any:
    """The reference as the loop asks for it: from the trajectory, or streamed (then also the one
    `zenoh_io.RobotEndpoints` feeds)."""
    from khepera_rhc.reference import ReferenceSource, StreamedReference

    robot = prepared.config.robot
    if prepared.streamed:
        return StreamedReference(prepared.start_pose, robot.sample_time, prepared.options.reference_timeout)
    return ReferenceSource(prepared.trajectory, robot.sample_time, prepared.options.experiment)


def start_source(prepared: Prepared) -> Any:
    """What the controller's offline stage sees as r(0): a streamed run has no point yet, so the start
    pose standing still."""
    from khepera_rhc.reference import HeldReference, ReferenceSource

    robot = prepared.config.robot
    if prepared.streamed:
        return HeldReference(prepared.start_pose, robot.sample_time)
    return ReferenceSource(prepared.trajectory, robot.sample_time, prepared.options.experiment)


def run_context(prepared: Prepared, controller: Any, log: RunLog) -> dict[str, Any]:
    """The summary's description of the run, before its results."""
    options = prepared.options
    context = {
        "trajectory": prepared.trajectory.name,
        "controller": options.controller,
        "experiment": 2 if prepared.streamed else options.experiment,
        "robot": dataclasses.asdict(prepared.config.robot),
        "controller_params": _controller_params(controller),
        "start_pose": list(prepared.start_pose),
        "port": options.port if not options.mock else "mock",
        "mode": options.mode,
        "log": str(log.path),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "compensate": options.compensate,
    }
    if options.mock_args:
        context["mock_args"] = list(options.mock_args)
    if options.latency_ms or options.jitter_ms or options.motor_lag:
        context["sim_link"] = {
            "latency_ms": options.latency_ms,
            "jitter_ms": options.jitter_ms,
            "motor_lag": options.motor_lag,
        }
    return context


def run_info(prepared: Prepared) -> RunInfo:
    options, robot = prepared.options, prepared.config.robot
    return RunInfo(
        name=options.name,
        trajectory=prepared.trajectory.name,
        controller=options.controller,
        sample_time=robot.sample_time,
        max_speed=robot.max_speed,
        total_steps=prepared.steps,
        reference_path=None if prepared.streamed else prepared.trajectory.path_xy(),
    )


ENDED_WELL = (RunExit.completed, RunExit.remote_stop)  # exits of a run that did what it was asked (exit code 0)


def split_mock_args(text: str | None) -> tuple[str, ...]:
    """`--mock-args` as one shell-quoted string -> the arguments for mock-robot."""
    if text is None:
        return ()
    try:
        return tuple(shlex.split(text))
    except ValueError as exc:  # an unbalanced quote
        raise UsageError(f"--mock-args {text!r}: {exc}") from None


def _start_heading_wrapped(pose: tuple[float, float, float]) -> tuple[float, float, float]:
    from khepera_rhc.odometry import wrap_heading

    x, y, theta = pose
    if abs(theta) > 2 * math.pi:
        import logging

        logging.getLogger(__name__).warning(
            "--start heading %g rad is beyond +-2 pi (degrees?); taken as %.4f rad", theta, wrap_heading(theta)
        )
    return x, y, wrap_heading(theta)


def _check_mock_url(options: RunOptions) -> None:
    """A `kh4mock://` port's options are checked as mock-robot checks its own: a bad one is bad input."""
    from khepera_rhc.link import MOCK_URL_SCHEME

    if options.mode != RunMode.track or options.mock or not (options.port or "").startswith(MOCK_URL_SCHEME):
        return
    import urllib.parse

    from mock_robot.protocol_kh4mock import check_query

    try:
        check_query(urllib.parse.urlsplit(str(options.port)).query)
    except ValueError as exc:
        port = str(options.port)
        raise UsageError(f"--port {port if len(port) <= 80 else port[:77] + '...'}: {exc}") from None


def _check_mock_args(options: RunOptions) -> None:
    # Refused here, as bad input, rather than as a mock that fails to start once the run is under way.
    if not options.mock_args:
        return
    if not options.mock:
        raise UsageError("--mock-args needs --mock: it configures the bundled mock robot")
    from mock_robot.cli import parse_fault_args

    try:
        parse_fault_args(options.mock_args)
    except ValueError as exc:
        raise UsageError(f"--mock-args: {exc}") from None


def execute(
    prepared: Prepared,
    on_step: Callable | None = None,
    observers: Sequence[RunObserver] = (),
    device_factory: Callable[[Prepared], contextlib.AbstractContextManager] | None = None,
) -> RunSummary:
    """Run to the end; returns the summary (also written beside the log). Raises KeyboardInterrupt on
    Ctrl-C/SIGTERM after stopping the robot and writing the summary; RunFailed when the run failed."""
    from khepera_rhc.controllers import make_controller
    from khepera_rhc.loop import LoopConfig, LoopStats, link_errors, run_loop, start_controller, summarize

    options = prepared.options
    robot = prepared.config.robot
    controller = make_controller(options.controller, robot, prepared.config.controllers.get(options.controller, {}))
    # The offline stage (the RHC's SDP (20)) before connecting: a problem there is bad input, and
    # nothing has moved.
    start_controller(controller, start_source(prepared), prepared.start_pose)
    source = make_source(prepared)
    zenoh_stack = contextlib.ExitStack()
    endpoints = None
    if prepared.uses_zenoh:  # a session that cannot open is bad input, before anything moves
        from khepera_rhc import zenoh_io

        session = zenoh_io.open_session(zenoh_io.ZenohSettings(options.zenoh_connect, options.zenoh_listen))
        zenoh_stack.callback(session.close)
        endpoints = zenoh_io.RobotEndpoints(session, options.name, source if prepared.streamed else None)
        observers = [*observers, endpoints.publisher]
    # From the log on, a stop signal is polled, not raised: the run's way out must complete.
    interrupts.poll()
    try:
        log = RunLog(prepared.log_path, overwrite=options.overwrite)
    except BaseException:
        zenoh_stack.close()
        raise
    try:  # a set-up that fails before the robot is connected leaves nothing behind (docs/interface.md)
        loop_config = LoopConfig(
            steps=prepared.steps,
            start_pose=prepared.start_pose,
            dead_time=options.dead_time,
            compensate=options.compensate,
            stop_requested=interrupts.stop_requested,
            remote_stop=endpoints.commands.stop_requested if endpoints else (lambda: False),
        )
        context = run_context(prepared, controller, log)
        watchers = Observers([*observers, *([_CallbackObserver(on_step)] if on_step else [])])
        watchers.on_start(run_info(prepared))
    except BaseException:
        log.discard()
        zenoh_stack.close()
        raise
    cpu_start = time.process_time()
    stats = LoopStats(total_steps=prepared.steps, exit=RunExit.error)
    devices: list[Any] = []  # the device, once opened: its link counters even when connecting failed
    with zenoh_stack, interrupts.installed():
        interrupts.poll()
        try:
            if interrupts.stop_requested():  # during the set-up: do not even connect
                raise KeyboardInterrupt
            factory = device_factory or functools.partial(_default_device, opened=devices.append)
            with factory(prepared) as (device, clock):
                devices.append(device)
                try:
                    stats = run_loop(device, controller, source, robot, loop_config, log, clock, watchers)
                finally:
                    interrupts.disarm()  # the robot has been stopped; nothing may cut the rest short
        except KeyboardInterrupt:  # while connecting or starting the mock: nothing moved yet
            stats.exit = RunExit.interrupted
        except link_errors() as exc:  # the link failed while connecting: nothing moved yet
            stats.exit, stats.error = RunExit.link_lost, str(exc)
        finally:
            interrupts.disarm()  # also when connecting failed
            close_error = log.close()
            if close_error and stats.exit in ENDED_WELL:
                stats.exit, stats.error = RunExit.error, close_error
            summary = summarize(stats, **context)
            if interrupts.requested is not None:
                summary.signal = signal_name(interrupts.requested)
            link_stats = getattr(devices[-1], "stats", None) if devices else None
            if dataclasses.is_dataclass(link_stats) and not isinstance(link_stats, type):
                summary.link = dataclasses.asdict(link_stats)
            summary.cpu_s = time.process_time() - cpu_start
            summary.observer_errors = list(watchers.errors) or None
            if options.mock:
                summary.true_metrics, summary.true_metrics_error = _true_metrics(prepared)
            summary.zenoh = endpoints.summary_fields() if endpoints is not None else None
            summary_error = log.write_summary(summary)
            watchers.on_end(summary)
    if summary_error:
        stats.error = f"{stats.error}; {summary_error}" if stats.error else summary_error
    if stats.exit == RunExit.interrupted:
        raise Interrupted(stats.stopped or not stats.commanded, commanded=stats.commanded, signal_name=summary.signal)
    if stats.exit == RunExit.link_too_slow:  # nothing moved: the link and Ts do not fit together
        raise UsageError(f"{stats.error} (log: {log.path})")
    if stats.exit not in ENDED_WELL or summary_error:
        exit_ = RunExit.error if stats.exit in ENDED_WELL else stats.exit
        raise RunFailed(f"run ended: {exit_}: {stats.error}{_unstopped(stats)} (log: {log.path})")
    return summary


class _CallbackObserver:
    """A plain on_step callable (the console telemetry) as an observer."""

    def __init__(self, on_step: Callable[[Any, Any], None]):
        self.on_step = on_step

    def on_start(self, info: RunInfo) -> None:
        pass

    def on_end(self, summary: RunSummary) -> None:
        pass


def _true_metrics(prepared: Prepared) -> tuple[dict[str, Any] | None, str | None]:
    """The mock's true pose against the reference: (`true_metrics`, None), or (None, why not)."""
    from khepera_rhc.truth import mock_log_beside, true_metrics

    try:
        return true_metrics(prepared.log_path, mock_log_beside(prepared.log_path)), None
    except (OSError, ValueError) as exc:
        return None, str(exc)


def _unstopped(stats: Any) -> str:
    # No watchdog on the robot: say so when the last D,0,0 was not acknowledged.
    if stats.stopped or not stats.commanded:
        return ""
    return "; D,0,0 was not acknowledged: the robot may still be moving"


def _controller_params(controller: Any) -> dict[str, Any] | None:
    params = getattr(controller, "params", None)
    return dataclasses.asdict(params) if dataclasses.is_dataclass(params) and not isinstance(params, type) else None


@contextlib.contextmanager
def _default_device(
    prepared: Prepared, opened: Callable[[Any], None] = lambda device: None
) -> Iterator[tuple[Any, Any]]:
    options = prepared.options
    robot = prepared.config.robot
    if options.mode == RunMode.simulate:
        from khepera_rhc.sim import IdealRobot, PacedClock, SimClock, SimLink

        # A streamed reference arrives in real time: the simulation waits for it, step by step.
        clock = PacedClock() if prepared.streamed else SimClock()
        delayed = SimLink(latency=options.latency_ms / 1000, jitter=options.jitter_ms / 1000)
        yield IdealRobot(robot, prepared.start_pose, clock, robot.max_speed, delayed, options.motor_lag), clock
        return
    from khepera_rhc import link

    with contextlib.ExitStack() as stack:
        port = options.port
        if options.mock:
            from khepera_rhc.truth import mock_log_beside

            mock_log = mock_log_beside(prepared.log_path)  # the robot's side of the run
            port = stack.enter_context(
                link.start_mock(
                    options.robot,
                    prepared.start_pose,
                    log_path=mock_log,
                    extra_args=options.mock_args,
                    overwrite=options.overwrite,
                )
            )
        assert port is not None  # prepare: a track run has --port or --mock
        device = link.open_device(port, robot.max_speed)
        opened(device)
        stack.callback(device.close)
        # A robot left moving by an earlier run that died would move through the set-up and spoil the
        # encoder reset and the start pose: stop it first. Both retried for as long as the loop would
        # wait for a good reply: one glitch must not end a run.
        device.stop(deadline=device.clock.monotonic() + options.dead_time)
        device.reset_encoders(deadline=device.clock.monotonic() + options.dead_time)
        yield device, device.clock  # the port's time: wall time, or kh4mock://?clock=virtual's


default_device = _default_device  # the robot (or the mock, or the ideal robot) a run drives
