"""`khepera-rhc`: track, simulate, compare, report, bench, ping.

Heavy modules (cvxpy, matplotlib, the controllers) are imported inside the commands, so `--help`,
`ping` and `report` start fast. Exit codes (docs/interface.md): 0 done, 1 run failed, 2 bad usage or input,
130 interrupted.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TextIO

import typer

from drivers.protocol import FIRMWARE_MAX_SPEED
from khepera_rhc.errors import RunFailed, UsageError
from khepera_rhc.params import DEFAULT_ROBOT

if TYPE_CHECKING:
    from khepera_rhc.recording import RecordingOptions
    from khepera_rhc.run import RunOptions

app = typer.Typer(
    help="Input-constrained receding-horizon trajectory tracking for the K-Team Khepera IV.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130
LOGGERS = ("drivers", "khepera_rhc", "py.warnings")  # the link's events are logged under `drivers`
QUIET_UNLESS_VERBOSE = ("drivers", "py.warnings")  # libraries' warnings (numpy, cvxpy) too: shown with -v


def configure_logging(verbosity: int) -> None:
    """Diagnostics on stderr. Quiet: the application's warnings only; a failed run's outcome (a link
    lost, a stop not acknowledged) is the command's one line, so the driver's own account of it waits
    for -v, as do the libraries' warnings (numpy, cvxpy). -v: the link's events (retries, timeouts, reconnects, warnings); -vv: every detail."""
    import logging  # here: `--help` does not pay for it

    class StderrHandler(logging.StreamHandler[TextIO]):
        """Writes to whatever sys.stderr is at the time (a test runner swaps it between invocations)."""

        @property
        def stream(self) -> TextIO:
            return sys.stderr

        @stream.setter
        def stream(self, value: TextIO) -> None:
            pass

    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    logging.captureWarnings(True)  # a Python warning is a log record: one `khepera-rhc:` line at most, with -v
    warnings_logger = logging.getLogger("py.warnings")
    if _one_line not in warnings_logger.filters:
        warnings_logger.addFilter(_one_line)
    for name in LOGGERS:
        logger = logging.getLogger(name)
        logger.setLevel(logging.ERROR if name in QUIET_UNLESS_VERBOSE and verbosity <= 0 else level)
        if not any(getattr(h, "khepera_rhc_cli", False) for h in logger.handlers):
            handler = StderrHandler()
            handler.khepera_rhc_cli = True  # type: ignore[attr-defined]  # installed once per process
            handler.setFormatter(logging.Formatter("khepera-rhc: %(name)s: %(message)s"))
            logger.addHandler(handler)
        logger.propagate = False


def _one_line(record: Any) -> bool:
    """A logging filter: a warning's text (which ends with its source line) on one line."""
    record.msg = " ".join(str(record.msg).split())
    return True


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"khepera-rhc {version('khepera-rhc')}")
        raise typer.Exit()


@app.callback()
def global_options(
    verbose: int = typer.Option(
        0,
        "--verbose",
        "-v",
        count=True,
        help="diagnostics on stderr: -v the link's events (retries, timeouts, reconnects), -vv every detail",
    ),
    version: bool = typer.Option(
        False, "--version", is_eager=True, callback=_print_version, help="print the version and exit"
    ),
) -> None:
    configure_logging(verbose)


class Robot(StrEnum):
    khepera4 = "khepera4"
    paper = "paper"


def _say(text: str, err: bool = False) -> None:
    """Print; a terminal that is gone or a closed pipe (EIO, EPIPE) must not change how the run ends."""
    try:
        typer.echo(text, err=err)
    except OSError:
        _detach(2 if err else 1)


def _detach(fd: int) -> None:
    # Further writes (and the interpreter's flush at exit) go nowhere instead of failing again.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    except OSError:
        pass


def _interrupted_line(exc: BaseException) -> str:
    from khepera_rhc.interrupts import interrupts, signal_name

    signum = interrupts.requested
    by = f" by {getattr(exc, 'signal_name', None) or signal_name(signum)}" if signum is not None else ""
    if not getattr(exc, "commanded", False):
        return f"interrupted{by} before any wheel command was sent"
    if getattr(exc, "stopped", False):
        return f"interrupted{by}; robot sent D,0,0"
    return f"interrupted{by}; D,0,0 was not acknowledged: the robot may still be moving"


def _fail(message: str, code: int) -> None:
    _say(f"khepera-rhc: {message}", err=True)
    raise typer.Exit(code)


def _guarded(action: Callable[[], Any]) -> Any:
    """Run a command body, turning the project's errors into one line and an exit code."""
    try:
        return action()
    except UsageError as exc:
        _fail(str(exc), EXIT_USAGE)
    except RunFailed as exc:
        _fail(str(exc), EXIT_FAILED)
    except KeyboardInterrupt as exc:
        _say(f"khepera-rhc: {_interrupted_line(exc)}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED) from None
    except Exception as exc:  # the driver's typed errors: one line, no traceback
        from drivers.errors import KheperaError

        if isinstance(exc, KheperaError):
            _fail(str(exc), EXIT_FAILED)
        raise


TRAJECTORY_HELP = (
    "'eight', 'circle' (the paper's, with their start poses), a CSV file with header t,x,y (s, m), "
    "or 'zenoh': points streamed on khepera/NAME/reference (needs --start)"
)
CONTROLLER_HELP = "rhc (the paper's online law), rhc-offline, fl-pd, blazic, kuhne-mpc, klancar-mpc"

# The options track and simulate share, declared once.
TrajectoryArg = Annotated[str, typer.Argument(help=TRAJECTORY_HELP)]
ControllerOpt = Annotated[str, typer.Option(help=CONTROLLER_HELP)]
RobotOpt = Annotated[
    Robot, typer.Option(help="parameter preset: khepera4 (K-Team geometry) or paper (the paper's values)")
]
ConfigOpt = Annotated[
    Path | None, typer.Option(help="TOML file overriding \\[robot] and \\[controller.NAME] parameters")
]
StartOpt = Annotated[str | None, typer.Option(help="start pose x,y,theta (m, m, rad); default: the trajectory's")]
DurationOpt = Annotated[float | None, typer.Option(help="seconds to run; default: the trajectory's length")]
MaxSpeedOpt = Annotated[
    int | None,
    typer.Option(
        help=f"wheel speed limit in speed units (1 to {FIRMWARE_MAX_SPEED}); "
        f"default: the config's \\[robot] max_speed, else {DEFAULT_ROBOT.max_speed}"
    ),
]
LogOpt = Annotated[
    Path | None,
    typer.Option(
        help="CSV log path (a JSON summary is written beside it); default runs/<time>-<trajectory>-<controller>.csv"
    ),
]
ExperimentOpt = Annotated[int, typer.Option(help="1: the reference and its derivatives known ahead; 2: only r(k)")]
McapOpt = Annotated[
    Path | None,
    typer.Option(
        rich_help_panel="Foxglove",
        help="record the run's Foxglove channels (/NAME/state, pose, reference, scene, summary) to this MCAP file; "
        "an existing file is refused unless --overwrite (needs the foxglove extra)",
    ),
]
FoxgloveOpt = Annotated[
    str | None,
    typer.Option(
        metavar="[HOST:]PORT",
        rich_help_panel="Foxglove",
        help="serve the same channels live to the Foxglove app over WebSocket; alone, --foxglove serves the "
        "app's default ws://127.0.0.1:8765; HOST defaults to 127.0.0.1 (needs the foxglove extra)",
    ),
]
OverwriteOpt = Annotated[
    bool,
    typer.Option(
        "--overwrite", help="replace an existing log and its summary, and an existing --mcap file (refused otherwise)"
    ),
]
McapOverwriteOpt = Annotated[bool, typer.Option("--overwrite", help="allow replacing an existing --mcap file")]
WorkspaceOpt = Annotated[
    float | None,
    typer.Option(
        help="metres from the start the reference may reach (default 10); a point beyond is refused as bad input"
    ),
]
CompensateOpt = Annotated[
    bool,
    typer.Option(
        "--compensate/--no-compensate",
        help="delay-compensated control: the pose and the reference predicted to when the command takes effect "
        "(estimated from the link's round trips), the command shaped for [robot] motor_lag; "
        "a no-op without delay or lag",
    ),
]
ZENOH_PANEL = "Zenoh"
ZenohOpt = Annotated[
    bool,
    typer.Option(
        "--zenoh",
        rich_help_panel=ZENOH_PANEL,
        help="open a Zenoh peer session: state on khepera/NAME/state, summary on khepera/NAME/summary, "
        'a {"stop": true} on khepera/NAME/cmd stops the run (needs the zenoh extra)',
    ),
]
ZenohConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--zenoh-connect",
        metavar="ENDPOINT",
        rich_help_panel=ZENOH_PANEL,
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; turns multicast scouting off)",
    ),
]
ZenohListenOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--zenoh-listen",
        metavar="ENDPOINT",
        rich_help_panel=ZENOH_PANEL,
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; turns multicast scouting off)",
    ),
]
NameOpt = Annotated[str, typer.Option(rich_help_panel=ZENOH_PANEL, help="the robot's name in every Zenoh key")]
ReferenceTimeoutOpt = Annotated[
    float,
    typer.Option(
        rich_help_panel=ZENOH_PANEL,
        help="with the trajectory zenoh: seconds without a fresh point before the robot is held stopped",
    ),
]


def _zenoh_options(zenoh: bool, connect: list[str] | None, listen: list[str] | None, name: str, timeout: float):
    return {
        "zenoh": zenoh,
        "zenoh_connect": tuple(connect or ()),
        "zenoh_listen": tuple(listen or ()),
        "name": name,
        "reference_timeout": timeout,
    }


def _run(options: RunOptions, live: bool | None, recording: RecordingOptions | None = None) -> None:
    import contextlib

    from khepera_rhc.interrupts import interrupts
    from khepera_rhc.run import execute, prepare
    from khepera_rhc.telemetry import make_telemetry

    # For the rest of the process: a Ctrl-C or SIGTERM from here on ends the run cleanly (exit 130),
    # and once the run has ended more of them cannot cut the summary or the exit code short.
    interrupts.install(raising=True)  # until the run connects: reading a FIFO trajectory may block

    prepared = prepare(options)
    title = f"{prepared.trajectory.name} · {options.controller}"
    robot = prepared.config.robot
    telemetry = make_telemetry(live, title, prepared.steps, robot.sample_time, robot.max_speed, prepared.streamed)
    with contextlib.ExitStack() as stack:
        observers = []
        if recording is not None and recording.wanted:
            # Before anything moves: an existing --mcap file or a busy port is bad usage (exit 2).
            sink, channels = recording.open([options.name])
            stack.enter_context(sink)
            observers.extend(channels)
            if sink.url:
                typer.echo(f"foxglove: serving {sink.url} (Foxglove app: Open connection, Foxglove WebSocket)")
        stack.enter_context(telemetry)
        summary = execute(prepared, observers=[*observers, telemetry])  # the display is an observer too
    m = summary.metrics
    _say(
        f"{summary.exit}: {summary.steps} steps, IAE {m['IAE']:.3f} ISE {m['ISE']:.3f} "
        f"ITAE {m['ITAE']:.3f} ITSE {m['ITSE']:.3f}, max |cmd| {summary.max_abs_cmd}, "
        f"misses {summary.deadline_misses}, fallbacks {summary.fallbacks}\n"
        f"log: {summary.log}"
    )


@app.command(
    help=f"Track a trajectory on the robot (or on the mock robot with --mock) at Ts = {DEFAULT_ROBOT.sample_time:g} s."
)
def track(
    trajectory: TrajectoryArg,
    port: str = typer.Option(
        "/dev/rfcomm0", help="serial device path or pyserial URL (socket://host:port, rfc2217://...)"
    ),
    mock: bool = typer.Option(
        False,
        "--mock",
        help="start the bundled mock robot on a pseudo-terminal and drive it through the same serial stack",
    ),
    controller: ControllerOpt = "rhc",
    robot: RobotOpt = Robot.khepera4,
    config: ConfigOpt = None,
    start: StartOpt = None,
    duration: DurationOpt = None,
    max_speed: MaxSpeedOpt = None,
    log: LogOpt = None,
    live: bool | None = typer.Option(
        None, "--live/--no-live", help="live console telemetry; default: when stdout is a terminal"
    ),
    experiment: ExperimentOpt = 1,
    workspace: WorkspaceOpt = None,
    compensate: CompensateOpt = True,
    dead_time: float = typer.Option(1.0, help="seconds without a good reply before the link counts as lost"),
    mock_args: str | None = typer.Option(
        None,
        "--mock-args",
        metavar="OPTIONS",
        rich_help_panel="Testing",
        help="with --mock: mock-robot fault-injection options, quoted as one argument, "
        "e.g. --mock-args '--garble 0.01 --latency 5 --seed 3' (see mock-robot --help)",
    ),
    zenoh: ZenohOpt = False,
    zenoh_connect: ZenohConnectOpt = None,
    zenoh_listen: ZenohListenOpt = None,
    name: NameOpt = "khepera",
    reference_timeout: ReferenceTimeoutOpt = 0.5,
    mcap: McapOpt = None,
    foxglove: FoxgloveOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    from khepera_rhc.recording import RecordingOptions
    from khepera_rhc.results import RunMode
    from khepera_rhc.run import RunOptions, split_mock_args
    from khepera_rhc.trajectories import DEFAULT_WORKSPACE

    def action() -> None:
        options = RunOptions(
            mode=RunMode.track,
            trajectory=trajectory,
            controller=controller,
            robot=robot.value,
            config=config,
            start=start,
            duration=duration,
            max_speed=max_speed,
            log=log,
            experiment=experiment,
            port=port,
            mock=mock,
            dead_time=dead_time,
            mock_args=split_mock_args(mock_args),
            overwrite=overwrite,
            workspace=DEFAULT_WORKSPACE if workspace is None else workspace,
            compensate=compensate,
            **_zenoh_options(zenoh, zenoh_connect, zenoh_listen, name, reference_timeout),
        )
        _run(options, live, RecordingOptions(mcap, foxglove, overwrite))

    _guarded(action)


@app.command()
def simulate(
    trajectory: TrajectoryArg,
    controller: ControllerOpt = "rhc",
    robot: RobotOpt = Robot.khepera4,
    config: ConfigOpt = None,
    start: StartOpt = None,
    duration: DurationOpt = None,
    max_speed: MaxSpeedOpt = None,
    log: LogOpt = None,
    live: bool | None = typer.Option(
        False, "--live/--no-live", help="console telemetry (off by default: it runs faster than real time)"
    ),
    experiment: ExperimentOpt = 1,
    workspace: WorkspaceOpt = None,
    compensate: CompensateOpt = True,
    latency: float = typer.Option(
        0.0, "--latency", metavar="MS", help="simulated link: one-way delay each way, ms (as mock-robot --latency)"
    ),
    jitter: float = typer.Option(
        0.0, "--jitter", metavar="MS", help="simulated link: U(0, MS) more delay, drawn for each direction"
    ),
    motor_lag: float = typer.Option(
        0.0,
        "--motor-lag",
        metavar="S",
        help="simulated motors' first-order lag, s (tell the controller with [robot] motor_lag in --config)",
    ),
    zenoh: ZenohOpt = False,
    zenoh_connect: ZenohConnectOpt = None,
    zenoh_listen: ZenohListenOpt = None,
    name: NameOpt = "khepera",
    reference_timeout: ReferenceTimeoutOpt = 0.5,
    mcap: McapOpt = None,
    foxglove: FoxgloveOpt = None,
    overwrite: OverwriteOpt = False,
) -> None:
    """Run the same loop against an ideal kinematic robot (optionally behind a delayed link, with lagging
    motors), as fast as the computer allows (in real time with the trajectory zenoh: it waits for the
    streamed points)."""
    from khepera_rhc.recording import RecordingOptions
    from khepera_rhc.results import RunMode
    from khepera_rhc.run import RunOptions
    from khepera_rhc.trajectories import DEFAULT_WORKSPACE

    options = RunOptions(
        mode=RunMode.simulate,
        trajectory=trajectory,
        controller=controller,
        robot=robot.value,
        config=config,
        start=start,
        duration=duration,
        max_speed=max_speed,
        log=log,
        experiment=experiment,
        overwrite=overwrite,
        workspace=DEFAULT_WORKSPACE if workspace is None else workspace,
        compensate=compensate,
        latency_ms=latency,
        jitter_ms=jitter,
        motor_lag=motor_lag,
        **_zenoh_options(zenoh, zenoh_connect, zenoh_listen, name, reference_timeout),
    )
    _guarded(lambda: _run(options, live, RecordingOptions(mcap, foxglove, overwrite)))


@app.command()
def fleet(
    fleet_file: Path = typer.Argument(
        ...,
        metavar="FLEET.toml",
        help="\\[\\[robot]] tables: name, port or mock = true, trajectory (built-in, CSV or zenoh), "
        "optional start, controller, config",
    ),
    duration: float | None = typer.Option(None, help="seconds to run every robot; default: each trajectory's length"),
    log_dir: Path | None = typer.Option(
        None, help="one CSV log and JSON summary per robot, DIR/NAME.csv and DIR/NAME.json; default runs/<time>-fleet"
    ),
    live: bool | None = typer.Option(
        None, "--live/--no-live", help="a live table, one line per robot; default: when stdout is a terminal"
    ),
    dead_time: float = typer.Option(1.0, help="seconds without a good reply before a robot's link counts as lost"),
    zenoh: ZenohOpt = False,
    zenoh_connect: ZenohConnectOpt = None,
    zenoh_listen: ZenohListenOpt = None,
    reference_timeout: ReferenceTimeoutOpt = 0.5,
    mcap: McapOpt = None,
    foxglove: FoxgloveOpt = None,
    overwrite: McapOverwriteOpt = False,
) -> None:
    """Drive several robots from one process on one clock (every robot's step k at the same deadline).
    A robot whose link fails is stopped and dropped while the others go on. Exit code: the worst of the
    robots' (2 bad input, 1 a run failed, 130 interrupted, 0)."""
    import contextlib
    import sys

    from khepera_rhc.fleet import FleetOptions, dashboard, robot_options, run_fleet
    from khepera_rhc.recording import RecordingOptions

    def action() -> int:
        from khepera_rhc.interrupts import interrupts

        interrupts.install()
        options = FleetOptions(
            path=fleet_file,
            duration=duration,
            log_dir=log_dir,
            zenoh=zenoh,
            zenoh_connect=tuple(zenoh_connect or ()),
            zenoh_listen=tuple(zenoh_listen or ()),
            reference_timeout=reference_timeout,
            dead_time=dead_time,
        )
        shown = sys.stdout.isatty() if live is None else live
        recording = RecordingOptions(mcap, foxglove, overwrite)
        with contextlib.ExitStack() as stack:
            recorders = {}
            if recording.wanted:
                # One file and one server for the fleet, channels per robot name; refused (exit 2) before
                # anything moves, like the run itself.
                names = [o.name for o in robot_options(options, options.log_dir or Path("runs"))]
                sink, channels = recording.open(names)
                stack.enter_context(sink)
                recorders = dict(zip(names, channels))
                if sink.url:
                    typer.echo(f"foxglove: serving {sink.url} (Foxglove app: Open connection, Foxglove WebSocket)")
            code, robots = run_fleet(
                options,
                display=lambda robots: dashboard(robots, shown),
                extra_observers=lambda p: [recorders[p.options.name]] if p.options.name in recorders else [],
            )
        for robot in robots:
            summary = robot.summary
            if summary is None:
                continue
            m = summary.metrics
            error = f" ({summary.error})" if summary.error else ""
            typer.echo(
                f"{robot.name}: {summary.exit}{error}: {summary.steps} steps, IAE {m['IAE']:.3f}, "
                f"period p99 {summary.period_ms.get('p99') or 0:.1f} ms, log {summary.log}"
            )
        return code

    code = _guarded(action)
    if code:
        raise typer.Exit(code)


@app.command()
def ping(
    port: str = typer.Option("/dev/rfcomm0", help="serial device path or pyserial URL"),
    mock: bool = typer.Option(False, "--mock", help="ping the bundled mock robot instead"),
) -> None:
    """Open the link and print the firmware version and the battery voltage."""

    def action() -> None:
        from khepera_rhc import link

        if mock:
            with link.start_mock() as device_path:
                info = link.ping(device_path)
        else:
            info = link.ping(port)
        typer.echo(f"firmware {info['version']}, battery {info['battery_v']:.2f} V ({info['port']})")

    _guarded(action)


@app.command()
def compare(
    json_path: Path | None = typer.Option(None, "--json", help="write one JSON object per run to this file"),
    markdown: Path | None = typer.Option(None, help="write the tables as Markdown to this file"),
    plots: Path | None = typer.Option(None, help="directory for one four-panel PNG per run (needs matplotlib)"),
    controllers: str | None = typer.Option(None, help="comma-separated subset of controllers; default all six"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace existing --json and --markdown files and an earlier --plots DIR's files"
    ),
) -> None:
    """Every controller on both paper trajectories in both experiments, simulated with the paper preset;
    prints Tables I-V beside the paper's figures. Every output is checked before the first run."""
    from khepera_rhc.compare import run_compare

    _guarded(
        lambda: run_compare(
            json_path=json_path, markdown_path=markdown, plots_dir=plots, controllers=controllers, overwrite=overwrite
        )
    )


@app.command()
def report(
    log: Path = typer.Argument(..., help="a run log CSV written by track or simulate"),
    plot: Path | None = typer.Option(
        None, help="draw trajectory vs reference, wheel speeds, orientation and error to this PNG"
    ),
    mcap: Path | None = typer.Option(
        None,
        help="convert the run to an MCAP file with the live Foxglove channels (/NAME/state, pose, reference, "
        "scene, summary); needs the foxglove extra",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="allow replacing an existing --plot or --mcap file"),
) -> None:
    """Tracking indices of a logged run, and optionally the four-panel figure or an MCAP file for Foxglove."""
    from khepera_rhc.report import run_report

    _guarded(lambda: run_report(log, plot, mcap, overwrite))


@app.command()
def bench(
    steps: int = typer.Option(500, help="number of random admissible states to time"),
    json_output: bool = typer.Option(False, "--json", help="print one JSON object instead of a table"),
    seed: int = typer.Option(0, help="random seed for the states"),
) -> None:
    """Time the default controller's per-step computation against the plain cvxpy path."""
    from khepera_rhc.bench import run_bench

    _guarded(lambda: run_bench(steps=steps, as_json=json_output, seed=seed))


def with_default_foxglove_address(argv: list[str]) -> list[str]:
    """A bare `--foxglove` (no [HOST:]PORT after it) means the Foxglove app's default address: typer has no
    option with an optional value, so the default is filled in here."""
    if "--foxglove" not in argv:
        return argv
    import re

    from khepera_rhc.recording import DEFAULT_HOST, DEFAULT_PORT

    address = re.compile(r"^(.*:)?\d+$")
    out: list[str] = []
    for i, token in enumerate(argv):
        out.append(token)
        following = argv[i + 1] if i + 1 < len(argv) else None
        if token == "--foxglove" and (following is None or not address.match(following)):
            out.append(f"{DEFAULT_HOST}:{DEFAULT_PORT}")
    return out


def main() -> None:
    try:
        app(args=with_default_foxglove_address(sys.argv[1:]))
    finally:
        from khepera_rhc.interrupts import interrupts

        interrupts.block()  # a late signal must not change the exit code the run chose
        try:
            sys.stdout.flush()
        except OSError:  # stdout closed (`| head -1`) or the terminal gone: exit quietly all the same
            _detach(1)


if __name__ == "__main__":
    main()
