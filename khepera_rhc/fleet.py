"""`khepera-rhc fleet FLEET.toml`: several robots from one process on one clock.

Every robot's step k is due at the same instant, start + k Ts. Each robot steps in a thread of its own,
so a robot whose link stalls (its reads retried up to their share of the step) delays no other; the
serial round trips of all robots overlap. A robot whose run ends (its link failed, its trajectory is
done) is stopped and dropped while the others go on; every robot is stopped on every way out.

FLEET.toml holds one `[[robot]]` table per robot:

    [[robot]]
    name = "k1"                 # its log DIR/k1.csv, its Zenoh keys khepera/k1/...
    mock = true                 # or: port = "/dev/rfcomm0"
    trajectory = "eight"        # a built-in, a CSV file (relative to FLEET.toml), "zenoh" or "ros2"
    start = "0.6,0,3.1416"      # optional (x, y, theta); needed for "zenoh" and CSVs without one
    controller = "rhc"          # optional
    config = "k1.toml"          # optional, relative to FLEET.toml

Exit code: the worst of the robots' outcomes, 2 (bad input, before anything moves) over 1 (a robot's
run failed) over 130 (interrupted) over 0.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from khepera_rhc.errors import UsageError
from khepera_rhc.interrupts import interrupts
from khepera_rhc.observers import Observers, RunObserver
from khepera_rhc.results import RunExit, RunMode, RunSummary
from khepera_rhc.run import (
    ROS2_STREAMED,
    STREAMED,
    STREAMED_KINDS,
    Prepared,
    RunOptions,
    default_device,
    make_source,
    prepare,
    remote_stops,
    run_context,
    run_info,
    start_source,
)
from khepera_rhc.runlog import RunLog, StepRow

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
ROBOT_KEYS = ("name", "port", "mock", "trajectory", "start", "controller", "config")
START_MARGIN = 0.05  # s between the last robot's first read and the fleet's step 0
SWITCH_INTERVAL = 0.0005  # s, the interpreter's thread switch interval while the fleet runs


@dataclass(frozen=True)
class FleetOptions:
    path: Path
    duration: float | None = None
    log_dir: Path | None = None
    zenoh: bool = False
    zenoh_connect: tuple[str, ...] = ()
    zenoh_listen: tuple[str, ...] = ()
    reference_timeout: float = 0.5
    dead_time: float = 1.0
    ros2: str | None = None  # "dds" or "zenoh": every robot a ROS 2 node /NAME/khepera_rhc
    ros_domain_id: int | None = None
    ros2_router: str = "tcp/127.0.0.1:7447"
    rosbag: Path | None = None  # one ROS 2 bag for the fleet
    overwrite: bool = False  # replace an existing rosbag DIR


def _start_text(value: Any, where: str) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, list) and len(value) == 3 and all(isinstance(v, int | float) for v in value):
        return ",".join(repr(float(v)) for v in value)
    raise UsageError(f"{where}: start must be 'x,y,theta' or [x, y, theta] (m, m, rad), got {value!r}")


def _relative(base: Path, text: str) -> str:
    path = Path(text).expanduser()
    return str(path if path.is_absolute() else base / path)


def robot_options(fleet: FleetOptions, log_dir: Path) -> list[RunOptions]:
    """FLEET.toml -> one RunOptions per robot, every field checked; UsageError (exit 2) for bad input."""
    from khepera_rhc.trajectories import BUILTIN

    try:
        data = tomllib.loads(fleet.path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UsageError(f"fleet file {fleet.path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"fleet file {fleet.path} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"fleet file {fleet.path}: {exc}") from None
    unknown = sorted(set(data) - {"robot"})
    if unknown:
        raise UsageError(f"fleet file {fleet.path}: unknown table(s) {', '.join(unknown)}; it holds [[robot]] tables")
    tables = data.get("robot")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise UsageError(f"fleet file {fleet.path}: needs at least one [[robot]] table")
    base = fleet.path.parent
    options, names = [], set()
    for number, table in enumerate(tables, start=1):
        where = f"{fleet.path}, robot {number}"
        extra = sorted(set(table) - set(ROBOT_KEYS))
        if extra:
            raise UsageError(f"{where}: unknown key(s) {', '.join(extra)}; a robot has {', '.join(ROBOT_KEYS)}")
        name = table.get("name")
        if not isinstance(name, str):
            raise UsageError(f'{where}: needs name = "..."')
        from khepera_rhc.zenoh_io import check_name

        check_name(name)
        if name in names:
            raise UsageError(f"{where}: the name {name!r} is taken by another robot")
        names.add(name)
        where = f"{fleet.path}, robot {name}"
        mock = table.get("mock", False)
        port = table.get("port")
        if not isinstance(mock, bool) or (port is not None and not isinstance(port, str)):
            raise UsageError(f'{where}: mock is true or false, port a string ("/dev/rfcomm0")')
        if mock == (port is not None):
            raise UsageError(f'{where}: give either port = "..." or mock = true')
        trajectory = table.get("trajectory")
        if not isinstance(trajectory, str):
            raise UsageError(f'{where}: needs trajectory = "eight", "circle", a CSV file, "zenoh" or "ros2"')
        if trajectory not in BUILTIN and trajectory not in STREAMED_KINDS:
            trajectory = _relative(base, trajectory)
        controller = table.get("controller", "rhc")
        config = table.get("config")
        if not isinstance(controller, str) or (config is not None and not isinstance(config, str)):
            raise UsageError(f"{where}: controller and config are strings")
        start = table.get("start")
        options.append(
            RunOptions(
                trajectory=trajectory,
                controller=controller,
                config=Path(_relative(base, config)) if config else None,
                start=None if start is None else _start_text(start, where),
                duration=fleet.duration,
                log=log_dir / f"{name}.csv",
                mode=RunMode.track,
                port=port,
                mock=mock,
                dead_time=fleet.dead_time,
                name=name,
                zenoh=fleet.zenoh,
                zenoh_connect=fleet.zenoh_connect,
                zenoh_listen=fleet.zenoh_listen,
                reference_timeout=fleet.reference_timeout,
                ros2=fleet.ros2,
                ros_domain_id=fleet.ros_domain_id,
                ros2_router=fleet.ros2_router,
            )
        )
    return options


class LastRow:
    """An observer that keeps the latest row, for the dashboard."""

    def __init__(self) -> None:
        self.row: StepRow | None = None

    def on_start(self, info: Any) -> None:
        pass

    def on_step(self, row: StepRow, stats: Any) -> None:
        self.row = row

    def on_end(self, summary: Any) -> None:
        pass


@dataclass
class FleetRobot:
    """One robot of the fleet: what it runs, and its observers (a recorder is added per robot)."""

    prepared: Prepared
    controller: Any
    source: Any
    log: RunLog
    observers: list[RunObserver]
    last: LastRow = field(default_factory=LastRow)
    endpoints: Any = None  # zenoh_io.RobotEndpoints with a session
    ros2: Any = None  # ros2.session.Ros2Robot with --ros2 or --rosbag
    loop: Any = None  # loop.ControlLoop, its device set once connected
    watchers: Observers | None = None
    context: dict[str, Any] = field(default_factory=dict)
    link_stats: Any = None
    summary: RunSummary | None = None
    thread: threading.Thread | None = None
    gate: SenseGate | None = None
    closed: bool = False

    @property
    def name(self) -> str:
        return self.prepared.options.name

    @property
    def exit(self) -> str:
        if self.summary is not None:
            return str(self.summary.exit)
        return str(self.loop.stats.exit) if self.loop is not None else "connecting"


def exit_code(exits: Sequence[str]) -> int:
    """The worst outcome: a failed run (1) over an interrupted one (130) over success (0)."""
    if any(e not in (RunExit.completed, RunExit.remote_stop, RunExit.interrupted) for e in exits):
        return EXIT_FAILED
    if any(e == RunExit.interrupted for e in exits):
        return EXIT_INTERRUPTED
    return EXIT_OK


def default_log_dir(root: Path = Path("runs")) -> Path:
    return root / f"{time.strftime('%Y%m%d-%H%M%S')}-fleet"


class SenseGate:
    """Step k computes once every robot of the fleet has read its encoders for step k (or after
    GATE_SHARE of the step): a solver in native code holds the GIL, and would otherwise delay the other
    robots' waking and sampling by its solve time, a jitter on their periods."""

    def __init__(self, names: Sequence[str], timeout: float):
        self._done = threading.Condition()
        self._active = set(names)
        self._sensed: dict[str, int] = {}
        self.timeout = timeout

    def sensed(self, name: str, k: int) -> None:
        with self._done:
            self._sensed[name] = k
            self._done.notify_all()
            self._done.wait_for(lambda: all(self._sensed.get(n, -1) >= k for n in self._active), self.timeout)

    def drop(self, name: str) -> None:
        with self._done:
            self._active.discard(name)
            self._done.notify_all()


GATE_SHARE = 0.2  # of Ts: the longest a robot's compute waits for the others' encoder reads


Display = Callable[[Sequence[FleetRobot]], contextlib.AbstractContextManager[Callable[[], None]]]


def run_fleet(
    fleet: FleetOptions,
    display: Display | None = None,
    extra_observers: Callable[[Prepared], Sequence[RunObserver]] = lambda prepared: (),
) -> tuple[int, list[FleetRobot]]:
    """Drive the fleet to the end; (exit code, robots). Bad input raises UsageError before anything
    moves. `extra_observers(prepared)` adds observers per robot (recorders)."""
    from khepera_rhc.controllers import make_controller
    from khepera_rhc.loop import start_controller

    if fleet.duration is not None and not (math.isfinite(fleet.duration) and fleet.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {fleet.duration}")
    log_dir = fleet.log_dir or default_log_dir()
    prepared = [prepare(options) for options in robot_options(fleet, log_dir)]
    if fleet.rosbag is not None:
        from khepera_rhc.ros2.bag import check_bag_target

        check_bag_target(fleet.rosbag, fleet.overwrite)
    sample_times = {p.config.robot.sample_time for p in prepared}
    if len(sample_times) != 1:
        raise UsageError(f"the robots of a fleet share one clock: one sample time for all, got {sorted(sample_times)}")
    ts = sample_times.pop()
    for p in prepared:
        if p.log_path.exists() or p.log_path.with_suffix(".json").exists():
            raise UsageError(f"{p.log_path} exists: give another --log-dir (a fleet never overwrites a log)")
    controllers = []
    for p in prepared:  # every offline stage before anything connects: a failure is bad input
        options = p.options
        params = p.config.controllers.get(options.controller, {})
        controller = make_controller(options.controller, p.config.robot, params)
        start_controller(controller, start_source(p), p.start_pose)
        controllers.append(controller)
    robots: list[FleetRobot] = []
    with contextlib.ExitStack() as stack:
        session = None
        if fleet.zenoh or any(p.uses_zenoh for p in prepared):
            from khepera_rhc import zenoh_io

            session = zenoh_io.open_session(zenoh_io.ZenohSettings(fleet.zenoh_connect, fleet.zenoh_listen))
            stack.callback(session.close)
        ros2_run = None
        if fleet.ros2 is not None or fleet.rosbag is not None:  # one participant and one bag for the fleet
            from khepera_rhc import ros2
            from khepera_rhc.ros2.session import Ros2Run

            chosen = None if fleet.ros2 is None else ros2.settings(fleet.ros2, fleet.ros_domain_id, fleet.ros2_router)
            ros2_run = stack.enter_context(Ros2Run(chosen, fleet.rosbag, fleet.overwrite))
        for p, controller in zip(prepared, controllers):
            source = make_source(p)
            robot = FleetRobot(p, controller, source, RunLog(p.log_path), [*extra_observers(p)])
            robot.observers.append(robot.last)
            if session is not None:
                from khepera_rhc import zenoh_io

                streamed = p.options.trajectory == STREAMED
                robot.endpoints = zenoh_io.RobotEndpoints(session, robot.name, source if streamed else None)
                robot.observers.append(robot.endpoints.publisher)
            if ros2_run is not None:
                streamed = p.options.trajectory == ROS2_STREAMED
                robot.ros2 = ros2_run.robot(robot.name, p.config.robot, source if streamed else None)
                robot.observers.extend(robot.ros2.observers)
            robots.append(robot)
        abort = threading.Event()  # the fleet itself failed: every robot ends at its next step
        switch_interval = sys.getswitchinterval()
        # A robot's thread that wakes at its deadline while another computes waits for the GIL up to
        # the switch interval (5 ms by default): that much jitter on its period. 0.5 ms bounds it.
        sys.setswitchinterval(SWITCH_INTERVAL)
        stack.callback(sys.setswitchinterval, switch_interval)
        with interrupts.installed():
            try:
                _drive(robots, ts, stack, display, abort)
            finally:
                abort.set()
                interrupts.disarm()
                for robot in robots:
                    if robot.thread is not None:
                        robot.thread.join(timeout=robot.prepared.options.dead_time + 2 * ts + 2.0)
                for robot in robots:  # every way out: any robot not yet stopped is stopped now
                    _close(robot)
    return exit_code([robot.exit for robot in robots]), robots


def _drive(
    robots: list[FleetRobot], ts: float, stack: contextlib.ExitStack, display: Display | None, abort: threading.Event
) -> None:
    from drivers.device import WallClock
    from khepera_rhc.loop import ControlLoop, LoopConfig, link_errors

    clock = WallClock()
    gate = SenseGate([robot.name for robot in robots], GATE_SHARE * ts)
    for robot in robots:
        p = robot.prepared
        robot.watchers = Observers(robot.observers)
        robot.context = run_context(p, robot.controller, robot.log)
        loop_config = LoopConfig(
            steps=p.steps,
            start_pose=p.start_pose,
            dead_time=p.options.dead_time,
            stop_requested=lambda: interrupts.stop_requested() or abort.is_set(),
            remote_stop=remote_stops(robot.endpoints.commands if robot.endpoints else None, robot.ros2),
            after_sense=functools.partial(gate.sensed, robot.name),
        )
        robot.gate = gate
        robot.loop = ControlLoop(
            None, robot.controller, robot.source, p.config.robot, loop_config, robot.log, clock, robot.watchers
        )
        robot.watchers.on_start(run_info(p))
    for robot in robots:  # connect each: one whose link fails is dropped, the others go on
        if interrupts.stop_requested():
            robot.loop.stats.exit = RunExit.interrupted
            continue
        try:
            device, _ = stack.enter_context(default_device(robot.prepared))
        except link_errors() as exc:
            robot.loop.stats.exit, robot.loop.stats.error = RunExit.link_lost, str(exc)
            continue
        robot.loop.device = device
        robot.link_stats = getattr(device, "stats", None)
    ready = [r for r in robots if r.loop.device is not None and r.loop.begin()]
    for robot in robots:
        if robot not in ready:
            _close(robot)
    with display(robots) if display else contextlib.nullcontext(lambda: None) as refresh:
        start = clock.monotonic() + START_MARGIN  # one clock: every robot's step k at start + k Ts
        for robot in ready:
            robot.thread = threading.Thread(target=_steps, args=(robot, start, ts), name=f"robot-{robot.name}")
            robot.thread.start()
        while any(r.thread is not None and r.thread.is_alive() for r in ready):
            time.sleep(0.25)
            refresh()
        refresh()


def _steps(robot: FleetRobot, start: float, ts: float) -> None:
    loop = robot.loop
    try:
        k = 0
        while loop.step(k, start + k * ts):
            k += 1
    finally:
        _close(robot)  # dropped from the fleet: stopped now, not when the others end


_close_lock = threading.Lock()


def _close(robot: FleetRobot) -> None:
    """Stop the robot (once), close its log, write its summary and tell its observers."""
    from khepera_rhc.loop import summarize

    with _close_lock:  # its own thread and the fleet's way out may both get here
        if robot.closed:
            return
        robot.closed = True
    if robot.gate is not None:
        robot.gate.drop(robot.name)  # the others no longer wait for its reads
    loop = robot.loop
    if loop is None:  # the fleet failed before this robot was set up
        robot.log.close()
        return
    if loop.device is not None:
        loop.finish()
    robot.log.close()
    summary = summarize(loop.stats, **(robot.context or run_context(robot.prepared, robot.controller, robot.log)))
    if dataclasses.is_dataclass(robot.link_stats) and not isinstance(robot.link_stats, type):
        summary.link = dataclasses.asdict(robot.link_stats)
    if robot.watchers is not None:
        summary.observer_errors = list(robot.watchers.errors) or None
    if robot.endpoints is not None:
        summary.zenoh = robot.endpoints.summary_fields()
    if robot.ros2 is not None:
        summary.ros2 = robot.ros2.summary_fields()
    robot.log.write_summary(summary)
    if robot.watchers is not None:
        robot.watchers.on_end(summary)
    robot.summary = summary


@contextlib.contextmanager
def dashboard(robots: Sequence[FleetRobot], live: bool) -> Iterator[Callable[[], None]]:
    """One line per robot: live (rich) on a terminal, else one block of lines every few seconds."""
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    def table() -> Table:
        # Narrow, unwrapped columns: one line per robot on an 80-column terminal.
        grid = Table(
            title=f"fleet · {len(robots)} robots", box=None, padding=(0, 1, 0, 0), header_style="bold underline"
        )
        for column in ("robot", "k", "t s", "x m", "y m", "θ", "err mm", "cmd", "status", "exit"):
            grid.add_column(column, no_wrap=True, overflow="ellipsis")
        for robot in robots:
            row = robot.last.row
            if row is None:
                grid.add_row(robot.name, *["-"] * 8, robot.exit)
                continue
            error = "-" if not math.isfinite(row.error) else f"{row.error * 1000:.1f}"
            grid.add_row(
                robot.name,
                str(row.k),
                f"{row.t:.2f}",
                f"{row.x:+.3f}",
                f"{row.y:+.3f}",
                f"{row.theta:+.2f}",
                error,
                f"{row.cmd_left:+d},{row.cmd_right:+d}",
                row.status,
                robot.exit,
            )
        return grid

    if live:
        with Live(table(), refresh_per_second=4, transient=False) as view:
            yield lambda: view.update(table())
        return
    console = Console(highlight=False)
    last = [0.0]

    def lines() -> None:
        now = time.monotonic()
        if now - last[0] < 5.0:  # the final state is the command's own report
            return
        last[0] = now
        for robot in robots:
            row = robot.last.row
            where = "-" if row is None else f"k={row.k} t={row.t:.2f}s pose=({row.x:+.3f},{row.y:+.3f}) {row.status}"
            console.print(f"{robot.name}: {where} exit={robot.exit}", markup=False)

    yield lines
