"""drivers.device and khepera_rhc.link against the mock robot: a separate process behind a real pty."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers.device import Khepera4, open_failure
from drivers.errors import ErrorReply, LinkError, MalformedReply, ReplyTimeout, UnexpectedReply
from drivers.protocol import FIRMWARE_MAX_SPEED, Version, encoder_delta
from khepera_rhc import link
from khepera_rhc.params import DEFAULT_ROBOT, PRESETS

P = PRESETS["khepera4"]
PULSES_PER_UNIT_SECOND = P.speed_unit / P.metres_per_pulse  # 1 unit = 1 pulse / 10 ms


@pytest.fixture(scope="module")
def mock_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("mock") / "mock.jsonl"


@pytest.fixture(scope="module")
def mock_port(mock_log: Path) -> Iterator[str]:
    with link.start_mock(log_path=mock_log) as port:
        yield port


@pytest.fixture
def robot(mock_port: str) -> Iterator[Khepera4]:
    with Khepera4.open(mock_port) as device:
        yield device


def faulty(tmp_path: Path, *args: str) -> contextlib.AbstractContextManager[str]:
    return link.start_mock(log_path=tmp_path / "mock.jsonl", extra_args=args)


def log_entries(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# --- normal exchanges -------------------------------------------------------------------------


def test_version_and_battery(robot: Khepera4) -> None:
    assert robot.version() == Version("C", 2)
    assert robot.battery() == 7412 and isinstance(robot.battery(), int)  # mV
    assert robot.battery(4) == 31.5  # °C
    with pytest.raises(ValueError):
        robot.battery(8)


def test_encoders_advance_by_the_commanded_speed(robot: Khepera4) -> None:
    robot.reset_encoders()
    assert robot.read_encoders() == (0, 0)
    before_command = time.monotonic()
    assert robot.set_speeds(100, 100) == (100, 100)
    after_command = time.monotonic()
    time.sleep(0.3)
    before_read = time.monotonic()
    left, right = robot.read_encoders()
    after_read = time.monotonic()
    # The mock moved from when it got D to when it got R; bracket that with our own clock.
    low = 100 * PULSES_PER_UNIT_SECOND * (before_read - after_command)
    high = 100 * PULSES_PER_UNIT_SECOND * (after_read - before_command)
    assert low - 1 <= left <= high + 1 and left == right
    assert 2800 < left < 3500  # ~100 units x 100 pulses/s x 0.3 s
    assert robot.read_speeds() == (100, 100)
    robot.stop()
    assert robot.read_speeds() == (0, 0)
    still = robot.read_encoders()
    time.sleep(0.1)
    assert robot.read_encoders() == still


def test_set_speeds_clamps_and_takes_integers_only(robot: Khepera4) -> None:
    limit = robot.max_speed
    assert limit < 400
    assert robot.set_speeds(400, -1000) == (limit, -limit)
    assert robot.read_speeds() == (limit, -limit)
    sent = robot.stats.requests
    for bad in (1.5, True, "10"):
        with pytest.raises(TypeError):
            robot.set_speeds(bad, 0)  # type: ignore[arg-type]
    assert robot.stats.requests == sent  # nothing was sent
    robot.stop()


def test_max_speed_never_exceeds_the_firmware_limit(mock_port: str) -> None:
    with Khepera4.open(mock_port, max_speed=FIRMWARE_MAX_SPEED) as device:
        assert device.set_speeds(5000, -5000) == (FIRMWARE_MAX_SPEED, -FIRMWARE_MAX_SPEED)
        device.stop()
    for bad in (0, 1201, 2.5):
        with pytest.raises(ValueError):
            Khepera4.open(mock_port, max_speed=bad)  # type: ignore[arg-type]


def test_close_stops_the_robot_and_the_log_shows_it(mock_port: str, mock_log: Path) -> None:
    device = Khepera4.open(mock_port)
    device.set_speeds(120, -40)
    assert device.close() is True
    assert device.close() is False  # already closed: nothing sent
    rx = [e["rx"] for e in log_entries(mock_log)]
    assert rx[-3:] == ["B", "D,120,-40", "D,0,0"]  # connect quirk request, command, final stop
    assert all(set(e) >= {"t", "rx", "tx", "pose"} for e in log_entries(mock_log))


def test_stats_count_requests(robot: Khepera4) -> None:
    start = robot.stats.requests
    robot.version()
    robot.read_encoders()
    assert robot.stats.requests == start + 2
    assert robot.stats.retries == 0 and robot.stats.errors == 0


def test_encoder_wrap_through_the_link(tmp_path: Path) -> None:
    with faulty(tmp_path, f"--encoders={2**31 - 100},{-(2**31) + 100}") as port, Khepera4.open(port) as device:
        before = device.read_encoders()
        device.set_speeds(100, -100)
        time.sleep(0.2)
        after = device.read_encoders()
        device.stop()
    assert after[0] < 0 < after[1]  # both counters wrapped
    forward, backward = encoder_delta(after[0], before[0]), encoder_delta(after[1], before[1])
    assert 1500 < forward < 2600 and -2600 < backward < -1500


def test_tcp_link(tmp_path: Path) -> None:
    with link.mock_process(["--tcp", "127.0.0.1:0"]) as url, Khepera4.open(url) as device:
        assert device.version() == Version("C", 2)
        assert device.set_speeds(50, 50) == (50, 50)
        time.sleep(0.1)
        assert device.read_encoders()[0] > 0


def test_ping_and_start_mock_cleanup() -> None:
    with link.start_mock() as port:
        assert link.ping(port) == {"port": port, "version": "C.2", "battery_v": pytest.approx(7.412)}
    deadline = time.monotonic() + 2
    while os.path.exists(port) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not os.path.exists(port)  # the mock is gone and its pty with it


def test_start_mock_reports_a_mock_that_cannot_start() -> None:
    with pytest.raises(link.MockFailed) as info:
        with link.start_mock(extra_args=["--garble", "7"]):
            pass
    assert "exited before it was ready" in str(info.value) and "probability" in str(info.value)
    assert "\n" not in str(info.value)


# --- faults the driver must see ---------------------------------------------------------------


def test_ignore_first_is_absorbed_at_connect(tmp_path: Path) -> None:
    with faulty(tmp_path, "--ignore-first") as port, Khepera4.open(port) as device:
        assert device.version(retries=0) == Version("C", 2)
    first = log_entries(tmp_path / "mock.jsonl")[0]
    assert first["rx"] == "B" and first["tx"] is None and first["fault"] == "ignore-first"


def test_stall_times_out_and_retries_cannot_help(tmp_path: Path) -> None:
    with faulty(tmp_path, "--stall-after-requests", "2") as port, Khepera4.open(port) as device:
        device.version()  # requests 1 (connect) and 2 are answered
        begin = time.monotonic()
        with pytest.raises(ReplyTimeout) as info:
            device.read_encoders()
        assert 0.28 < time.monotonic() - begin < 0.5
        assert port in str(info.value) and "R" in str(info.value)
        sent = device.stats.requests
        with pytest.raises(ReplyTimeout):
            device.read_encoders(retries=2)
        assert device.stats.requests == sent + 3 and device.stats.retries == 2
        begin = time.monotonic()
        with pytest.raises(ReplyTimeout):
            device.read_encoders(deadline=time.monotonic() + 0.1)  # retries until the deadline only
        assert time.monotonic() - begin < 0.2
        with pytest.raises(ReplyTimeout, match="deadline"):
            device.read_encoders(deadline=time.monotonic() - 1)


def test_drop_after_requests_is_a_link_error(tmp_path: Path) -> None:
    with faulty(tmp_path, "--drop-after-requests", "2") as port:
        device = Khepera4.open(port)
        device.version()
        with pytest.raises(LinkError) as info:
            device.read_encoders(retries=3)  # not retried: the device is gone
        assert "link lost" in str(info.value) and port in str(info.value)
        assert device.stats.retries == 0
        assert device.close() is False


def test_drop_after_seconds_is_a_link_error(tmp_path: Path) -> None:
    with faulty(tmp_path, "--drop-after-seconds", "0.5") as port, Khepera4.open(port) as device:
        device.version()
        time.sleep(0.6)
        with pytest.raises(LinkError):
            device.version()


def test_tcp_drop_is_a_link_error(tmp_path: Path) -> None:
    with link.mock_process(["--tcp", "127.0.0.1:0", "--drop-after-requests", "2"]) as url:
        device = Khepera4.open(url)
        device.version()
        with pytest.raises((LinkError, ReplyTimeout)):
            device.version()
        device.close(stop=False)


@pytest.mark.parametrize(
    "fault, error", [("--garble", MalformedReply), ("--truncate", MalformedReply), ("--error-rate", ErrorReply)]
)
def test_bad_replies_raise_typed_errors(tmp_path: Path, fault: str, error: type) -> None:
    with faulty(tmp_path, fault, "1") as port:
        device = Khepera4.open(port)
        for request in (device.version, device.read_encoders, device.stop):
            with pytest.raises(error):
                request()
        assert device.stats.errors == 3
        device.close(stop=False)


def test_retries_ride_through_random_faults(tmp_path: Path) -> None:
    args = ("--seed", "3", "--error-rate", "0.2", "--garble", "0.1", "--truncate", "0.1")
    with faulty(tmp_path, *args) as port, Khepera4.open(port, timeout=0.1) as device:
        for _ in range(25):
            assert device.read_encoders(retries=10) == (0, 0)
        assert device.stats.retries > 0
        assert device.stats.errors == device.stats.retries  # every failure was retried to success


def test_late_replies_are_not_taken_for_the_next_request(tmp_path: Path) -> None:
    # 200 ms each way (a 0.4 s round trip), the driver waits 0.25 s after connecting: each late reply
    # lands during a later request, which still reaches the robot (the server discards only the input
    # that has arrived when it replies).
    with faulty(tmp_path, "--latency", "200") as port:
        device = Khepera4.open(port, timeout=0.3)  # B at 0 s, its reply due at 0.4 s: missed
        device.timeout = 0.25
        with pytest.raises(UnexpectedReply, match="got 'b'"):  # R at 0.3 s meets B's reply at 0.4 s
            device.read_encoders()
        with pytest.raises(ReplyTimeout):  # E at 0.4 s: R's reply is due at 0.7 s, past 0.65 s
            device.read_speeds()
        with pytest.raises(UnexpectedReply, match="got 'r'"):  # E again at 0.65 s meets R's reply at 0.7 s
            device.read_speeds()
        device.close(stop=False)
    assert [e["rx"] for e in log_entries(tmp_path / "mock.jsonl")][:3] == ["B", "R", "E"]  # all served


def test_latency_within_the_timeout_is_fine(tmp_path: Path) -> None:
    with faulty(tmp_path, "--latency", "60") as port, Khepera4.open(port) as device:
        begin = time.monotonic()
        assert device.version() == Version("C", 2)
        assert time.monotonic() - begin >= 0.06


# --- ports that cannot be opened --------------------------------------------------------------


def assert_one_line(error: LinkError, port: str, *words: str) -> None:
    text = str(error)
    assert "\n" not in text and port in text, text
    for word in words:
        assert word in text, text


def test_nonexistent_port(tmp_path: Path) -> None:
    port = str(tmp_path / "rfcomm9")
    with pytest.raises(LinkError) as info:
        Khepera4.open(port)
    assert_one_line(info.value, port, "does not exist", "rfcomm bind")


@pytest.mark.parametrize("kind", ["file", "devnull", "directory"])
def test_not_a_serial_device(tmp_path: Path, kind: str) -> None:
    if kind == "file":
        port = tmp_path / "notes.txt"
        port.write_text("hello")
    else:
        port = Path("/dev/null") if kind == "devnull" else tmp_path
    with pytest.raises(LinkError) as info:
        link.open_device(str(port), max_speed=DEFAULT_ROBOT.max_speed)
    assert_one_line(info.value, str(port), "serial device")


def test_busy_port(mock_port: str) -> None:
    holder = serial.Serial(mock_port, exclusive=True)  # someone else has it
    try:
        with pytest.raises(LinkError) as info:
            Khepera4.open(mock_port)
        assert_one_line(info.value, mock_port, "busy", "another program")
    finally:
        holder.close()
    with Khepera4.open(mock_port) as first:  # and a second driver on the same robot is refused too
        with pytest.raises(LinkError, match="busy"):
            Khepera4.open(mock_port)
        assert first.version() == Version("C", 2)


def test_nothing_listening_on_tcp() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    port = f"socket://127.0.0.1:{free}"
    with pytest.raises(LinkError) as info:
        Khepera4.open(port)
    assert_one_line(info.value, port, "refused")


def test_unknown_url_scheme() -> None:
    with pytest.raises(LinkError) as info:
        Khepera4.open("bluetooth://robot")
    assert_one_line(info.value, "bluetooth://robot", "socket://")


def test_permission_denied_names_the_dialout_group() -> None:
    # Tests run as root here, where EACCES cannot happen; the mapping is what matters.
    cause = PermissionError(errno.EACCES, "Permission denied")
    try:
        raise serial.SerialException(errno.EACCES, "could not open port /dev/rfcomm0") from cause
    except serial.SerialException as exc:
        error = open_failure("/dev/rfcomm0", exc)
    assert_one_line(error, "/dev/rfcomm0", "permission denied", "dialout")


def test_the_mock_ends_with_the_program_that_started_it_even_when_killed_outright(tmp_path) -> None:
    script = tmp_path / "starter.py"
    script.write_text(
        "import sys, time\n"
        "from khepera_rhc import link\n"
        "with link.start_mock() as port:\n"
        "    print(port, flush=True)\n"
        "    time.sleep(60)\n"
    )
    starter = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        port = starter.stdout.readline().strip()
        assert os.path.exists(port)
        starter.kill()  # SIGKILL: no chance to stop the mock itself
        starter.wait()
        deadline = time.monotonic() + 5
        while os.path.exists(port) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not os.path.exists(port)  # the mock is gone and its pty with it
    finally:
        if starter.poll() is None:
            starter.kill()


# --- issue 9: the driver stands alone, the real-robot path does not load the mock -------------


def imported_after(statement: str) -> set[str]:
    """The top-level packages a fresh interpreter has loaded after `statement`."""
    code = f"import sys\n{statement}\nprint(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    done = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=60, check=True)
    return set(done.stdout.split())


def test_the_driver_imports_neither_the_application_nor_the_mock() -> None:
    loaded = imported_after("import drivers.device, drivers.protocol, drivers.errors")
    assert "drivers" in loaded and "serial" in loaded
    assert not loaded & {"khepera_rhc", "mock_robot", "numpy"}


def test_the_real_robot_path_does_not_load_the_mock() -> None:
    loaded = imported_after("from khepera_rhc import link")
    assert "khepera_rhc" in loaded and "mock_robot" not in loaded


def test_the_parent_death_variable_is_the_mocks() -> None:
    from mock_robot.cli import PARENT_ENV

    assert link.PARENT_ENV == PARENT_ENV


def test_the_firmware_ceiling_has_one_owner() -> None:
    from drivers.protocol import FIRMWARE_MAX_SPEED
    from khepera_rhc import params

    assert params.FIRMWARE_MAX_SPEED is FIRMWARE_MAX_SPEED == 1200
