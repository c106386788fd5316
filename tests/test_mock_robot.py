"""The mock robot as a client sees it: raw bytes through a real pseudo-terminal (or TCP), no driver.

Expectations come from kh4server's documented behaviour (khepera-iv.md) and from closed-form
kinematics with the preset geometry, never from the mock's own code.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers.protocol import FIRMWARE_MAX_SPEED
from khepera_rhc.link import mock_process
from khepera_rhc.params import PRESETS
from mock_robot.kh4server import c_atoi, request_text, split_args

QUIET = 0.3  # s: how long "no reply" is waited for


@contextlib.contextmanager
def raw_mock(tmp_path: Path, *args: str) -> Iterator[tuple[serial.SerialBase, Path]]:
    log = tmp_path / "mock.jsonl"
    with mock_process(["--pty", "--log", str(log), *args]) as device:
        port = serial.serial_for_url(device, timeout=0.01)
        try:
            yield port, log
        finally:
            port.close()


def read_reply(port: serial.SerialBase, wait: float = QUIET) -> bytes:
    """Whatever arrives within `wait`, up to and including a first \\n."""
    until = time.monotonic() + wait
    data = b""
    while b"\n" not in data and time.monotonic() < until:
        data += port.read(max(1, port.in_waiting))
    return data


def ask(port: serial.SerialBase, request: bytes, wait: float = QUIET) -> bytes:
    port.write(request)
    return read_reply(port, wait)


def log_entries(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


# --- the line discipline ----------------------------------------------------------------------


def test_framing_is_canonical(tmp_path: Path) -> None:
    with raw_mock(tmp_path) as (port, log):
        assert ask(port, b"B") == b""  # no newline: not delivered
        assert ask(port, b"\n") == b"b,C,2\r\n"  # the newline completes the line
        assert ask(port, b"B\r") == b""  # a lone \r is not a delivery
        assert ask(port, b"\n") == b"b,C,2\r\n"  # ... reading stopped at the \r
        assert ask(port, b"R\r\n") == b"r,0,0\r\n"
        assert ask(port, b"\n") == b""  # an empty line gets no reply
        assert ask(port, b"b\n") == b"$\r\n"  # lowercase
        assert ask(port, b"Q\n") == b"$\r\n"  # unknown
        assert ask(port, b"A,1\n") == b"$\r\n"  # the Braitenberg demo is not emulated
        assert [e["rx"] for e in log_entries(log)] == ["B", "B", "R", "b", "Q", "A,1"]


def test_arguments_are_read_with_atoi(tmp_path: Path) -> None:
    with raw_mock(tmp_path) as (port, _):
        assert ask(port, b"D,12.7,abc\n") == b"d\r\n"
        assert ask(port, b"E\n") == b"e,12,0\r\n"  # cut at the dot; garbage -> 0
        assert ask(port, b"D, -30,+5x\n") == b"d\r\n"
        assert ask(port, b"E\n") == b"e,-30,5\r\n"  # leading space, signs, stop at a non-digit
        assert ask(port, b"D,50\n") == b"d\r\n"  # no count check for D: the missing one reads 0
        assert ask(port, b"E\n") == b"e,50,0\r\n"
        assert ask(port, b"D,,-20\n") == b"d\r\n"  # strtok: an empty field vanishes
        assert ask(port, b"E\n") == b"e,-20,0\r\n"
        assert ask(port, b"D,5000,-9999\n") == b"d\r\n"
        assert (
            ask(port, b"E\n") == f"e,{FIRMWARE_MAX_SPEED},-{FIRMWARE_MAX_SPEED}\r\n".encode()
        )  # the motor controller's ceiling
        long_line = b"D," + b"0" * 85 + b"5,7\n"  # past 82 characters the line is not read
        assert ask(port, long_line) == b"d\r\n"
        assert ask(port, b"E\n") == b"e,0,0\r\n"  # not 5,7
        assert ask(port, b"D,0,0\n") == b"d\r\n"


def test_replies_to_the_command_set(tmp_path: Path) -> None:
    with raw_mock(tmp_path) as (port, _):
        assert ask(port, b"V,0\n") == b"v,7412\r\n"
        assert ask(port, b"V,4\n") == b"v,31.5\r\n"  # temperature, one decimal
        assert ask(port, b"V,5\n") == b"v,86\r\n"
        assert ask(port, b"V,8\n") == b"$\r\n"
        assert ask(port, b"V\n") == b"$\r\n"  # V needs exactly one argument
        assert ask(port, b"V,0,1\n") == b"$\r\n"
        assert ask(port, b"V,65536\n") == b"v,7412\r\n"  # the index is stored in a short
        for request, letter in [
            (b"I\n", b"i"),
            (b"M\n", b"m"),
            (b"U,0\n", b"u"),
            (b"H,1,2,3\n", b"h"),
            (b"J,1,2,3,4,5\n", b"j"),
            (b"Z\n", b"z"),
            (b"F,0,0\n", b"f"),
            (b"L,0,0\n", b"l"),
        ]:
            assert ask(port, request) == letter + b"\r\n"
        assert ask(port, b"K,1,2,3,4,5,6,7,8,9\n") == b"k\r\n"
        assert ask(port, b"K,1,2\n") == b"$\r\n"  # K checks its 9 arguments
        assert ask(port, b"G\n") == b"g,0,0,0,0,0\r\n"  # U,0 switched the ultrasound off
        assert ask(port, b"U,31\n") == b"u\r\n"
        assert len(ask(port, b"G\n").split(b",")) == 6
        assert len(ask(port, b"N\n").split(b",")) == 13
        assert len(ask(port, b"O\n").split(b",")) == 13
        assert len(ask(port, b"S\n").split(b",")) == 31


def test_pending_input_is_discarded_before_each_reply(tmp_path: Path) -> None:
    with raw_mock(tmp_path) as (port, log):
        port.write(b"R\nB\nE\n")  # the second and third requests arrive before the first reply
        assert read_reply(port) == b"r,0,0\r\n"
        assert read_reply(port) == b""
        assert [e["rx"] for e in log_entries(log)] == ["R"]


# --- the robot's motion -----------------------------------------------------------------------


def drive(port: serial.SerialBase, command: bytes, seconds: float) -> bytes:
    """Command the wheels, wait, return the R reply."""
    assert ask(port, command) == b"d\r\n"
    time.sleep(seconds)
    return ask(port, b"R\n")


def test_straight_line_from_start_pose(tmp_path: Path) -> None:
    p = PRESETS["khepera4"]
    with raw_mock(tmp_path, "--start=0.1,-0.2,0.5") as (port, log):
        counts = drive(port, b"D,100,100\n", 0.3)
    command, read = log_entries(log)
    assert command["pose"] == [0.1, -0.2, 0.5]
    dt = read["t"] - command["t"]
    distance = 100 * p.speed_unit * dt
    x, y, theta = read["pose"]
    assert x == pytest.approx(0.1 + distance * math.cos(0.5), abs=1e-6)
    assert y == pytest.approx(-0.2 + distance * math.sin(0.5), abs=1e-6)
    assert theta == pytest.approx(0.5, abs=1e-9)
    pulses = distance / p.metres_per_pulse
    left, right = map(int, counts.strip().split(b",")[1:])
    assert left == right and abs(left - pulses) <= 1.01


@pytest.mark.parametrize("preset", ["khepera4", "paper"])
def test_spin_in_place_uses_the_preset_geometry(tmp_path: Path, preset: str) -> None:
    p = PRESETS[preset]
    with raw_mock(tmp_path, "--robot", preset) as (port, log):
        drive(port, b"D,-100,100\n", 0.3)
    command, read = log_entries(log)
    rate = 2 * 100 * p.speed_unit / p.wheel_distance  # rad/s
    assert read["pose"][2] == pytest.approx(rate * (read["t"] - command["t"]), abs=1e-6)
    assert read["pose"][:2] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_arc_matches_the_closed_form_circle(tmp_path: Path) -> None:
    p = PRESETS["khepera4"]
    with raw_mock(tmp_path) as (port, log):
        drive(port, b"D,100,300\n", 0.4)
    command, read = log_entries(log)
    vl, vr = 100 * p.speed_unit, 300 * p.speed_unit
    omega = (vr - vl) / p.wheel_distance
    radius = (vl + vr) / 2 / omega
    turn = omega * (read["t"] - command["t"])
    expected = [radius * math.sin(turn), radius * (1 - math.cos(turn)), turn]  # centre of turn at (0, R)
    assert read["pose"] == pytest.approx(expected, abs=1e-6)


def test_encoders_wrap_at_int32(tmp_path: Path) -> None:
    with raw_mock(tmp_path, f"--encoders={2**31 - 1000},{-(2**31) + 1000}") as (port, _):
        assert ask(port, b"R\n") == f"r,{2**31 - 1000},{-(2**31) + 1000}\r\n".encode()
        counts = drive(port, b"D,200,-200\n", 0.3)
    left, right = map(int, counts.strip().split(b",")[1:])
    assert -(2**31) <= left < -(2**31) + 6000  # ~6000 pulses forward: past the top, wrapped
    assert 2**31 - 6000 < right <= 2**31 - 1


def test_motor_lag_is_first_order(tmp_path: Path) -> None:
    tau = 0.1
    with raw_mock(tmp_path, "--motor-lag", str(tau)) as (port, log):
        assert ask(port, b"D,200,200\n") == b"d\r\n"
        early = ask(port, b"E\n")
        time.sleep(0.5)
        late = ask(port, b"E\n")
    command, first, second = log_entries(log)
    for reply, entry in ((early, first), (late, second)):
        expected = 200 * (1 - math.exp(-(entry["t"] - command["t"]) / tau))
        speed = int(reply.split(b",")[1])
        assert abs(speed - expected) <= 1
    assert int(early.split(b",")[1]) < 100 and int(late.split(b",")[1]) >= 198


def test_slip_makes_the_robot_travel_less_than_its_encoders_say(tmp_path: Path) -> None:
    p = PRESETS["khepera4"]
    with raw_mock(tmp_path, "--slip", "0.25") as (port, log):
        counts = drive(port, b"D,150,150\n", 0.3)
    left = int(counts.split(b",")[1])
    travelled = log_entries(log)[-1]["pose"][0]
    assert travelled == pytest.approx(left * p.metres_per_pulse / 1.25, rel=1e-3)


# --- serving: TCP, signals, the link ----------------------------------------------------------


def test_tcp_serves_one_client_after_another(tmp_path: Path) -> None:
    with mock_process(["--tcp", "127.0.0.1:0"]) as url:
        assert url.startswith("socket://127.0.0.1:")
        host, port = url.removeprefix("socket://").split(":")
        for _ in range(2):  # the second connection is accepted after the first leaves
            with socket.create_connection((host, int(port)), timeout=2) as conn:
                conn.sendall(b"B\n")
                assert conn.recv(64) == b"b,C,2\r\n"
        link = serial.serial_for_url(url, timeout=0.5)
        try:
            link.write(b"V,4\n")
            assert link.read_until(b"\n") == b"v,31.5\r\n"
        finally:
            link.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_exits_zero_and_removes_the_link(tmp_path: Path, sig: signal.Signals) -> None:
    link = tmp_path / "kh4"
    process = subprocess.Popen(
        [sys.executable, "-m", "mock_robot", "--pty", "--link", str(link)], stdout=subprocess.PIPE, text=True
    )
    try:
        ready = process.stdout.readline()  # type: ignore[union-attr]
        assert ready.startswith("READY /dev/")
        assert os.path.realpath(link) == ready.split()[1]
        port = serial.serial_for_url(str(link), timeout=0.01)
        assert ask(port, b"B\n") == b"b,C,2\r\n"
        port.close()
        process.send_signal(sig)
        assert process.wait(5) == 0
        assert not link.is_symlink()
    finally:
        process.kill()
        process.wait()


def test_bad_options_exit_2() -> None:
    for args in (["--garble", "1.5"], ["--tcp", "nowhere"], ["--start", "1,2"], ["--tcp", ":0", "--link", "x"]):
        result = subprocess.run([sys.executable, "-m", "mock_robot", *args], capture_output=True, text=True)
        assert result.returncode == 2, args
        assert result.stdout == ""


# --- faults, on the wire ----------------------------------------------------------------------


def test_ignore_first(tmp_path: Path) -> None:
    with raw_mock(tmp_path, "--ignore-first") as (port, log):
        assert ask(port, b"B\n") == b""
        assert ask(port, b"B\n") == b"b,C,2\r\n"
        assert [e["tx"] for e in log_entries(log)] == [None, "b,C,2"]


def test_error_rate_answers_dollar_and_does_nothing(tmp_path: Path) -> None:
    with raw_mock(tmp_path, "--error-rate", "1") as (port, log):
        assert ask(port, b"D,100,100\n") == b"$\r\n"
        time.sleep(0.1)
        assert ask(port, b"R\n") == b"$\r\n"
    assert log_entries(log)[-1]["pose"] == [0.0, 0.0, 0.0]  # the D was not executed


def test_garble_and_truncate(tmp_path: Path) -> None:
    with raw_mock(tmp_path, "--garble", "1") as (port, _):
        for _ in range(5):
            reply = ask(port, b"R\n")
            assert reply.endswith(b"\r\n") and reply != b"r,0,0\r\n" and len(reply) == len(b"r,0,0\r\n")
    with raw_mock(tmp_path, "--truncate", "1") as (port, _):
        for _ in range(5):
            reply = ask(port, b"R\n")
            assert reply and b"\n" not in reply and b"r,0,0\r\n".startswith(reply)


def test_stall_keeps_the_device_open(tmp_path: Path) -> None:
    with raw_mock(tmp_path, "--stall-after-requests", "2") as (port, log):
        assert ask(port, b"B\n") == b"b,C,2\r\n"
        assert ask(port, b"D,100,100\n") == b"d\r\n"
        assert ask(port, b"D,0,0\n") == b""  # stalled: neither answered nor executed
        assert ask(port, b"R\n") == b""
        entries = log_entries(log)
    assert [e.get("fault") for e in entries] == [None, None, "stall", "stall"]
    assert entries[-1]["pose"][0] > 0  # still moving: the D,0,0 never reached the motors


@pytest.mark.parametrize("fault", [("--drop-after-requests", "1"), ("--drop-after-seconds", "0.4")])
def test_drop_hangs_up(tmp_path: Path, fault: tuple[str, str]) -> None:
    with raw_mock(tmp_path, *fault) as (port, _):
        assert ask(port, b"B\n") == b"b,C,2\r\n"
        time.sleep(0.5)
        with pytest.raises(serial.SerialException):
            ask(port, b"B\n")


def test_latency_and_jitter_delay_replies(tmp_path: Path) -> None:
    with raw_mock(tmp_path, "--latency", "80", "--jitter", "40") as (port, _):
        for _ in range(3):
            begin = time.monotonic()
            assert ask(port, b"B\n", wait=1.0) == b"b,C,2\r\n"
            assert 0.08 <= time.monotonic() - begin < 0.3


def run_faulty(tmp_path: Path, seed: int) -> list[tuple[str | None, str | None]]:
    args = ("--seed", str(seed), "--error-rate", "0.3", "--garble", "0.3", "--truncate", "0.2")
    with raw_mock(tmp_path, *args) as (port, log):
        for _ in range(30):
            ask(port, b"R\n", wait=0.05)
    return [(e["tx"], e.get("fault")) for e in log_entries(log)]


def test_faults_repeat_with_the_seed(tmp_path: Path) -> None:
    first, again, other = run_faulty(tmp_path, 7), run_faulty(tmp_path, 7), run_faulty(tmp_path, 8)
    assert first == again
    assert first != other
    faults = {f for _, f in first}
    assert {"error", "garble", "truncate", None} <= faults


# --- the C parsing helpers, against C semantics -------------------------------------------------


@pytest.mark.parametrize(
    "text, value",
    [
        (b"12", 12),
        (b"-7", -7),
        (b"+5", 5),
        (b"  \t42", 42),
        (b"12.7", 12),
        (b"abc", 0),
        (b"", 0),
        (b"-", 0),
        (b"3x4", 3),
        (b"99999999999", 2**31 - 1),
        (b"-99999999999", -(2**31)),
        (b"- 5", 0),
    ],
)
def test_c_atoi(text: bytes, value: int) -> None:
    assert c_atoi(text) == value


def test_split_args_like_strtok_into_char10_cells() -> None:
    assert split_args(b"D,120,-40") == [b"120", b"-40"]
    assert split_args(b"D") == [] and split_args(b"D,") == []
    assert split_args(b"D,,5,") == [b"5"]
    assert split_args(b"D 7,8") == [b"7", b"8"]  # the second character is skipped, whatever it is
    assert len(split_args(b"K," + b"1," * 20)) == 16
    # 12 characters run into the next cell, which the next argument then overwrites.
    assert split_args(b"D,123456789012,5") == [b"12345678905", b"5"]


def test_request_text() -> None:
    assert request_text(b"D,1,2\r") == b"D,1,2"
    assert request_text(b"B\rR") == b"B"
    assert request_text(b"x" * 100) == b"x" * 82


def test_the_mock_imports_nothing_of_the_application() -> None:
    # Its physics is what the odometry is checked against: it must not be the odometry.
    code = (
        "import sys, pkgutil, importlib, mock_robot\n"
        "for m in pkgutil.iter_modules(mock_robot.__path__):\n    if m.name != '__main__': importlib.import_module('mock_robot.' + m.name)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] in ('khepera_rhc', 'cvxpy', 'scipy'))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == ""
