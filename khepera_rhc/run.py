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
from khepera_rhc.params import FIRMWARE_MAX_SPEED, Config, load_config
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


@dataclass
class Prepared:
    options: RunOptions
    config: Config
    trajectory: Trajectory
    start_pose: tuple[float, float, float]
    steps: int
    log_path: Path


def prepare(options: RunOptions) -> Prepared:
    """Validate every input before anything moves; raises UsageError with one clear line."""
    if options.mode == RunMode.track and options.port is None and not options.mock:
        raise UsageError("a track run needs --port or --mock")
    if options.mode == RunMode.simulate and (options.port is not None or options.mock):
        raise UsageError("a simulated run drives the ideal robot: --port and --mock belong to track")
    if options.experiment not in (1, 2):
        raise UsageError(f"--experiment must be 1 or 2, got {options.experiment}")
    trajectory = load_trajectory(options.trajectory)
    from khepera_rhc.controllers import REGISTRY  # the registry imports no controller module

    config = load_config(options.robot, options.config, options.max_speed, known_controllers=REGISTRY)
    if options.start is not None:
        start_pose = parse_pose(options.start)
    elif trajectory.start_pose is not None:
        start_pose = trajectory.start_pose
    else:
        raise UsageError(
            f"trajectory {options.trajectory} sets no start pose: pass --start x,y,theta "
            "or add a line '# start: x,y,theta' to the file"
        )
    duration = trajectory.duration if options.duration is None else options.duration
    if not (math.isfinite(duration) and duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {duration}")
    if not (math.isfinite(options.dead_time) and options.dead_time > 0):
        raise UsageError(f"--dead-time must be a positive number of seconds, got {options.dead_time}")
    if not (math.isfinite(options.workspace) and options.workspace > 0):
        raise UsageError(f"--workspace must be a positive number of metres, got {options.workspace}")
    _check_mock_args(options)
    ts = config.robot.sample_time
    steps = int(math.floor(duration / ts + 1e-9)) + 1
    top_speed = FIRMWARE_MAX_SPEED * config.robot.speed_unit  # m/s: both wheels at the motors' ceiling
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
    inputs = [Path(options.trajectory)] if options.trajectory not in ("eight", "circle") else []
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


def split_mock_args(text: str | None) -> tuple[str, ...]:
    """`--mock-args` as one shell-quoted string -> the arguments for mock-robot."""
    if text is None:
        return ()
    try:
        return tuple(shlex.split(text))
    except ValueError as exc:  # an unbalanced quote
        raise UsageError(f"--mock-args {text!r}: {exc}") from None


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
    from khepera_rhc.reference import ReferenceSource

    options = prepared.options
    robot = prepared.config.robot
    controller = make_controller(options.controller, robot, prepared.config.controllers.get(options.controller, {}))
    # The offline stage (the RHC's SDP (20)) before connecting: a problem there is bad input, and
    # nothing has moved.
    start_controller(
        controller, ReferenceSource(prepared.trajectory, robot.sample_time, options.experiment), prepared.start_pose
    )
    # From the log on, a stop signal is polled, not raised: the run's way out must complete.
    interrupts.poll()
    log = RunLog(prepared.log_path, overwrite=options.overwrite)
    source = ReferenceSource(prepared.trajectory, robot.sample_time, options.experiment)
    loop_config = LoopConfig(
        steps=prepared.steps,
        start_pose=prepared.start_pose,
        dead_time=options.dead_time,
        stop_requested=interrupts.stop_requested,
    )
    context = {
        "trajectory": prepared.trajectory.name,
        "controller": options.controller,
        "experiment": options.experiment,
        "robot": dataclasses.asdict(robot),
        "controller_params": _controller_params(controller),
        "start_pose": list(prepared.start_pose),
        "port": options.port if not options.mock else "mock",
        "mode": options.mode,
        "log": str(log.path),
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    if options.mock_args:
        context["mock_args"] = list(options.mock_args)
    watchers = Observers([*observers, *([_CallbackObserver(on_step)] if on_step else [])])
    watchers.on_start(
        RunInfo(
            name=options.name,
            trajectory=prepared.trajectory.name,
            controller=options.controller,
            sample_time=robot.sample_time,
            max_speed=robot.max_speed,
            total_steps=prepared.steps,
            reference_path=prepared.trajectory.path_xy(),
        )
    )
    cpu_start = time.process_time()
    stats = LoopStats(total_steps=prepared.steps, exit=RunExit.error)
    devices: list[Any] = []  # the device, once opened: its link counters even when connecting failed
    with interrupts.installed():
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
            if close_error and stats.exit == RunExit.completed:
                stats.exit, stats.error = RunExit.error, close_error
            summary = summarize(stats, **context)
            if interrupts.requested is not None:
                summary.signal = signal_name(interrupts.requested)
            link_stats = getattr(devices[-1], "stats", None) if devices else None
            if dataclasses.is_dataclass(link_stats) and not isinstance(link_stats, type):
                summary.link = dataclasses.asdict(link_stats)
            summary.cpu_s = time.process_time() - cpu_start
            summary.observer_errors = list(watchers.errors) or None
            summary_error = log.write_summary(summary)
            watchers.on_end(summary)
    if summary_error:
        stats.error = f"{stats.error}; {summary_error}" if stats.error else summary_error
    if stats.exit == RunExit.interrupted:
        raise Interrupted(stats.stopped or not stats.commanded, commanded=stats.commanded, signal_name=summary.signal)
    if stats.exit != RunExit.completed or summary_error:
        exit_ = RunExit.error if stats.exit == RunExit.completed else stats.exit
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
        from khepera_rhc.sim import IdealRobot, SimClock

        clock = SimClock()
        yield IdealRobot(robot, prepared.start_pose, clock, robot.max_speed), clock
        return
    from khepera_rhc import link

    with contextlib.ExitStack() as stack:
        port = options.port
        if options.mock:
            mock_log = prepared.log_path.with_suffix(".mock.jsonl")  # the robot's side of the run
            port = stack.enter_context(
                link.start_mock(options.robot, prepared.start_pose, log_path=mock_log, extra_args=options.mock_args)
            )
        assert port is not None  # prepare: a track run has --port or --mock
        device = link.open_device(port, robot.max_speed)
        opened(device)
        # No D,0,0 of its own at close: the loop's way out (or the set-up's stop, retried for the dead
        # time) has sent it already, and one more failure would only repeat the run's error line.
        stack.callback(device.close, stop=False)
        # A robot left moving by an earlier run that died would move through the set-up and spoil the
        # encoder reset and the start pose: stop it first. Both retried for as long as the loop would
        # wait for a good reply: one glitch must not end a run.
        device.stop(deadline=device.clock.monotonic() + options.dead_time)
        device.reset_encoders(deadline=device.clock.monotonic() + options.dead_time)
        yield device, device.clock  # the port's time: wall time, or kh4mock://?clock=virtual's
