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

Each robot's run is a `run.RunSession`, as `track`'s is: the same log, summary, observers and way
out. The fleet only schedules their steps.

Exit code: the worst of the robots' outcomes (results.worst_exit_code), 2 (bad input, before anything
moves; a link too slow for Ts) over 1 (a robot's run failed) over 130 (interrupted) over 0.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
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
from khepera_rhc.observers import RunObserver, StepEvent
from khepera_rhc.results import RunMode, RunSummary, worst_code
from khepera_rhc.run import STREAMED, STREAMED_KINDS, Prepared, RunOptions, RunSession, prepare
from khepera_rhc.runlog import StepRow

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
    overwrite: bool = False  # replace existing logs and summaries (and the --mcap file)
    zenoh_scout: bool = False
    zenoh_config: Path | None = None
    ros2: str | None = None  # "dds" or "zenoh": every robot a ROS 2 node /NAME/khepera_rhc
    ros_domain_id: int | None = None
    ros2_router: str = "tcp/127.0.0.1:7447"
    rosbag: Path | None = None  # one ROS 2 bag for the fleet (--overwrite replaces an existing one)


def _start_text(value: Any, where: str) -> str:  # Any: a TOML value, checked here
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
    # A zenoh trajectory needs the session: asking for it in the fleet file is asking for --zenoh.
    streamed = any(isinstance(t.get("trajectory"), str) and t["trajectory"] == STREAMED for t in tables)
    options, names = [], set()
    ports: dict[str, str] = {}
    for number, table in enumerate(tables, start=1):
        where = f"{fleet.path}, robot {number}"
        extra = sorted(set(table) - set(ROBOT_KEYS))
        if extra:
            raise UsageError(f"{where}: unknown key(s) {', '.join(extra)}; a robot has {', '.join(ROBOT_KEYS)}")
        name = table.get("name")
        if not isinstance(name, str):
            raise UsageError(f'{where}: needs name = "..."')
        from khepera_rhc.observers.zenoh_io import check_name

        with _in_fleet_file(where):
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
        if port is not None:
            same = _port_identity(port)
            if same in ports:
                raise UsageError(f"{where}: port {port!r} is robot {ports[same]}'s too; a robot has a port of its own")
            ports[same] = name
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
                zenoh=fleet.zenoh or streamed,
                zenoh_connect=fleet.zenoh_connect,
                zenoh_listen=fleet.zenoh_listen,
                reference_timeout=fleet.reference_timeout,
                overwrite=fleet.overwrite,
                zenoh_scout=fleet.zenoh_scout,
                zenoh_config=fleet.zenoh_config,
                ros2=fleet.ros2,
                ros_domain_id=fleet.ros_domain_id,
                ros2_router=fleet.ros2_router,
            )
        )
    return options


def _port_identity(port: str) -> str:
    """What two robots must not share: the device a path resolves to (symlinks followed), or the URL."""
    if "://" in port:
        return port
    return os.path.realpath(os.path.expanduser(port))


# track's flags in a message about one robot of the fleet file: that robot's keys, or the fleet's flags
_KEYS = {"--start": "start", "--name": "name", "--controller": "controller", "--config": "config", "--log": "log"}
_FLAG = re.compile(r"--(start|name|controller|config|log)(?![\w-])")


@contextlib.contextmanager
def _in_fleet_file(where: str) -> Iterator[None]:
    """A UsageError about one robot names the fleet file, the robot and the key, not track's flags."""
    try:
        yield
    except UsageError as exc:
        message = _FLAG.sub(lambda m: _KEYS[m.group(0)], str(exc))
        raise UsageError(f"{where}: {message}") from None


class LastRow(RunObserver):
    """An observer that keeps the latest row, for the dashboard."""

    def __init__(self) -> None:
        self.row: StepRow | None = None

    def on_step(self, event: StepEvent) -> None:
        self.row = event.row


@dataclass
class FleetRobot:
    """One robot of the fleet: its run session, the dashboard's view of it and the thread stepping it."""

    session: RunSession
    last: LastRow = field(default_factory=LastRow)
    thread: threading.Thread | None = None
    gate: SenseGate | None = None

    @property
    def prepared(self) -> Prepared:
        return self.session.prepared

    @property
    def name(self) -> str:
        return self.session.name

    @property
    def summary(self) -> RunSummary | None:
        return self.session.summary

    @property
    def exit(self) -> str:
        if self.session.summary is None and self.session.loop is None and self.session.log is not None:
            return "connecting"
        return str(self.session.exit)

    def close(self) -> RunSummary:
        """Stopped and dropped from the fleet: nobody waits for its reads any more."""
        if self.gate is not None:
            self.gate.drop(self.name)
        return self.session.close()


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
    if fleet.duration is not None and not (math.isfinite(fleet.duration) and fleet.duration > 0):
        raise UsageError(f"--duration must be a positive number of seconds, got {fleet.duration}")
    log_dir = fleet.log_dir or default_log_dir()
    prepared = []
    for options in robot_options(fleet, log_dir):
        with _in_fleet_file(f"{fleet.path}, robot {options.name}"):
            prepared.append(prepare(options))
    if fleet.rosbag is not None:
        from khepera_rhc.ros2.bag import check_bag_target

        check_bag_target(fleet.rosbag, fleet.overwrite)
    sample_times = {p.config.robot.sample_time for p in prepared}
    if len(sample_times) != 1:
        raise UsageError(f"the robots of a fleet share one clock: one sample time for all, got {sorted(sample_times)}")
    ts = sample_times.pop()
    abort = threading.Event()  # the fleet itself failed: every robot ends at its next step
    gate = SenseGate([p.options.name for p in prepared], GATE_SHARE * ts)
    robots: list[FleetRobot] = []
    for p in prepared:  # every offline stage before anything connects: a failure is bad input
        with _in_fleet_file(f"{fleet.path}, robot {p.options.name}"):
            session = RunSession(
                p,
                [*extra_observers(p)],
                stop_requested=lambda: interrupts.stop_requested() or abort.is_set(),
                after_sense=_gate_for(gate, p.options.name),
                cpu_of_thread=True,
            )
        robots.append(FleetRobot(session, gate=gate))
    with contextlib.ExitStack() as stack:
        zenoh_session = None
        if any(p.uses_zenoh for p in prepared):
            from khepera_rhc.observers import zenoh_io

            settings = zenoh_io.ZenohSettings(
                fleet.zenoh_connect, fleet.zenoh_listen, fleet.zenoh_scout, fleet.zenoh_config
            )
            zenoh_session = zenoh_io.open_session(settings)
            stack.callback(zenoh_session.close)  # after every robot's summary went out on it
        ros2_run = None
        if fleet.ros2 is not None or fleet.rosbag is not None:  # one participant and one bag for the fleet
            from khepera_rhc import ros2
            from khepera_rhc.ros2.session import Ros2Run

            chosen = None if fleet.ros2 is None else ros2.settings(fleet.ros2, fleet.ros_domain_id, fleet.ros2_router)
            ros2_run = stack.enter_context(Ros2Run(chosen, fleet.rosbag, fleet.overwrite))
        switch_interval = sys.getswitchinterval()
        # A robot's thread that wakes at its deadline while another computes waits for the GIL up to
        # the switch interval (5 ms by default): that much jitter on its period. 0.5 ms bounds it.
        sys.setswitchinterval(SWITCH_INTERVAL)
        stack.callback(sys.setswitchinterval, switch_interval)
        opened: list[FleetRobot] = []
        try:
            for robot in robots:  # every log before anything connects: a log that cannot open is bad input
                robot.session.observers.append(robot.last)
                robot.session.open(zenoh_session, ros2_run)
                opened.append(robot)
            with interrupts.installed():
                interrupts.poll()
                try:
                    _drive(robots, ts, display)
                finally:
                    abort.set()
                    interrupts.disarm()
                    for robot in robots:
                        if robot.thread is not None:
                            robot.thread.join(timeout=robot.prepared.options.dead_time + 2 * ts + 2.0)
        finally:
            for robot in opened:  # every way out: any robot not yet stopped is stopped now
                robot.close()
    return worst_code(robot.session.exit_code for robot in robots), robots


def _gate_for(gate: SenseGate, name: str) -> Callable[[int], None]:
    return lambda k: gate.sensed(name, k)


def _drive(robots: list[FleetRobot], ts: float, display: Display | None) -> None:
    from drivers.device import WallClock

    clock = WallClock()
    connected = [robot for robot in robots if robot.session.connect()]  # one whose link fails is dropped
    ready = [robot for robot in connected if robot.session.begin()]
    for robot in robots:
        if robot not in ready:
            robot.close()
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
    try:
        k = 0
        while robot.session.step(k, start + k * ts):
            k += 1
    finally:
        robot.close()  # dropped from the fleet: stopped now, not when the others end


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
