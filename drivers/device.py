"""A Khepera IV running kh4server, over any pyserial port: a device path, `socket://`, a pty.

Strictly one request, one reply: the server discards its pending input before each reply, so a request
written before the previous reply arrived would be lost. Every request method can be retried as a fresh
request within a time budget (`deadline`, monotonic seconds) for the control loop.
"""

from __future__ import annotations

import errno
import functools
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import serial

try:
    from termios import error as TermiosError  # pyserial lets tcflush's error through on POSIX
except ImportError:  # pragma: no cover - Windows
    TermiosError = OSError  # type: ignore[assignment,misc]

from drivers import protocol
from drivers.errors import KheperaError, LinkError, MalformedReply, ReplyError, ReplyTimeout, ServerNotRunning
from drivers.protocol import FIRMWARE_MAX_SPEED, Battery, Reply, Version, WheelPair

R = TypeVar("R", bound=Reply)
T = TypeVar("T")
log = logging.getLogger(__name__)

POLL = 0.01  # s: pyserial read granularity; a reply is read as soon as it arrives, deadlines to ~10 ms
MAX_REPLY = 512  # bytes: longer than any reply; more without an end of line is garbage

_PAIRING = "is the robot on, in range, paired (bluetoothctl), bound (sudo rfcomm bind /dev/rfcomm0 <MAC> 1)"
_HINTS: dict[int, tuple[str, str]] = {
    errno.ENOENT: ("does not exist", f"{_PAIRING}? for no hardware use --mock"),
    errno.EACCES: ("permission denied", "are you in the dialout group (sudo usermod -aG dialout $USER, log in again)?"),
    errno.EBUSY: ("is busy", "is another program using it (another khepera-rhc, minicom, screen, MATLAB)?"),
    errno.ENOTTY: ("is not a serial device", "give a tty such as /dev/rfcomm0 or a URL such as socket://host:port"),
    errno.EISDIR: ("is a directory, not a serial device", "give a tty such as /dev/rfcomm0"),
    errno.ECONNREFUSED: ("refused the connection", f"{_PAIRING}? is kh4server (or mock-robot --tcp) running?"),
    errno.EHOSTDOWN: ("robot not reachable", f"{_PAIRING}?"),
    errno.EHOSTUNREACH: ("robot not reachable", f"{_PAIRING}?"),
    errno.ETIMEDOUT: ("connection timed out", f"{_PAIRING}?"),
    errno.EIO: ("I/O error", f"{_PAIRING}?"),
}
_HINTS[errno.EPERM] = _HINTS[errno.EACCES]
_HINTS[errno.EAGAIN] = _HINTS[errno.EBUSY]  # flock(LOCK_EX | LOCK_NB) held by another process


def _errno_of(exc: BaseException) -> int | None:
    """The OS error number behind a pyserial exception (it often keeps it only in the chain)."""
    seen: BaseException | None = exc
    while seen is not None:
        number = getattr(seen, "errno", None)
        if number is None and seen.args and isinstance(seen.args[0], int):
            number = seen.args[0]  # termios.error carries (errno, message) without .errno
        if isinstance(number, int):
            return number
        seen = seen.__cause__ or seen.__context__
    return None


def open_failure(port: str, exc: BaseException) -> LinkError:
    """A one-line LinkError saying why `port` could not be opened and what to check."""
    if isinstance(exc, ValueError):  # pyserial: unknown URL scheme or bad parameter
        return LinkError(port, f"cannot open: {exc}", "use a device path or socket://host:port, rfc2217://host:port")
    number = _errno_of(exc)
    problem, hint = _HINTS.get(
        -1 if number is None else number, (f"cannot open: {exc}", f"{_PAIRING}? is another program using it?")
    )
    return LinkError(port, problem, hint)


def _check_settings(max_speed: int, timeout: float) -> None:
    if isinstance(max_speed, bool) or not isinstance(max_speed, int) or not 1 <= max_speed <= FIRMWARE_MAX_SPEED:
        raise ValueError(f"max_speed must be an integer from 1 to {FIRMWARE_MAX_SPEED}, got {max_speed!r}")
    if not timeout > 0:
        raise ValueError(f"timeout must be > 0 s, got {timeout!r}")


# Said when nothing has answered since the port opened. kh4server reads a hung-up tty forever and never
# reopens it, so after the Bluetooth link was closed and reopened it no longer serves the robot's port.
NEVER_ANSWERED = (
    "nothing has answered since the port opened: if the Bluetooth link was closed and reopened, kh4server "
    "stopped serving it (it does not survive a hang-up): restart kh4server on the robot"
)


class Port(Protocol):
    """What the driver uses of a pyserial port (serial_for_url's result, kh4mock's in-process port)."""

    @property
    def is_open(self) -> bool: ...
    @property
    def in_waiting(self) -> int: ...
    def read(self, size: int = 1, /) -> bytes: ...
    def write(self, data: bytes, /) -> int | None: ...
    def reset_input_buffer(self) -> None: ...
    def close(self) -> None: ...


class Clock(Protocol):
    """The driver's time: `deadline`s are instants of `monotonic()`."""

    def monotonic(self) -> float: ...
    def sleep_until(self, deadline: float) -> None: ...


class WallClock:
    """Real time (time.monotonic), the clock of every real port."""

    def monotonic(self) -> float:
        return time.monotonic()

    def sleep_until(self, deadline: float) -> None:
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)


def port_clock(port: object) -> Clock:
    """The port's own clock if it keeps one (kh4mock://?clock=virtual: time that jumps), else wall time."""
    clock = getattr(port, "clock", None)
    if callable(getattr(clock, "monotonic", None)) and callable(getattr(clock, "sleep_until", None)):
        return clock  # type: ignore[return-value]  # checked structurally just above
    return WallClock()


@dataclass
class LinkStats:
    requests: int = 0  # request lines written, retries included
    retries: int = 0  # requests written again after a failed attempt
    errors: int = 0  # failed attempts: timeouts and bad replies
    last_error: str | None = None


class Khepera4:
    """The robot at the far end of a serial link. Use `Khepera4.open(port)`; a context manager.

    `clock` is the time deadlines are measured in (default: the port's own, see `port_clock`); a
    caller that waits between requests (the control loop) should wait on the same clock.
    """

    def __init__(
        self,
        port: Port,
        name: str,
        max_speed: int = 250,
        timeout: float = 0.3,
        clock: Clock | None = None,
    ) -> None:
        _check_settings(max_speed, timeout)
        self._port = port
        self.name = name
        self.max_speed = max_speed
        self.timeout = timeout
        self.clock = clock if clock is not None else port_clock(port)
        self.stats = LinkStats()
        self._answered = False  # any line received since the port opened

    @classmethod
    def open(
        cls, port: str, max_speed: int = 250, timeout: float = 0.3, baudrate: int = 115200, clock: Clock | None = None
    ) -> Khepera4:
        """Open `port` exclusively and get past the first-request quirk. Raises LinkError."""
        _check_settings(max_speed, timeout)
        try:
            link = serial.serial_for_url(port, baudrate=baudrate, timeout=POLL, write_timeout=timeout, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise open_failure(port, exc) from exc
        log.debug("%s: opened", port)
        try:
            device = cls(link, port, max_speed, timeout, clock)
            device._settle()
        except BaseException:
            link.close()
            raise
        return device

    # --- the exchange ---------------------------------------------------------------------------

    def _settle(self) -> None:
        # The server sometimes ignores the first request after the port opens: send a harmless one
        # and drop whatever comes back (a reply, garbage or nothing), so the next request is clean.
        request = protocol.encode_version()
        sent_at = self.clock.monotonic()
        self._write(request)
        try:
            line = self._read_line(sent_at + self.timeout, "B", sent_at)
        except ReplyError as exc:
            log.debug("%s: first request not answered (%s); going on", self.name, exc)
        else:
            self._check_echo(request, line)
            log.debug("%s: first request answered %r", self.name, line)
        self._discard_input()

    def _check_echo(self, request: bytes, line: bytes) -> None:
        # No server but the robot's tty open: its terminal echoes our request back (B\n as B\r\n).
        if protocol.is_echo(request, line):
            raise ServerNotRunning(self.name, line)

    def _io(self, action: Callable[[], T]) -> T:
        try:
            return action()
        except (serial.SerialException, OSError, TermiosError) as exc:
            hint = "is the robot on and in range, kh4server still running?"
            raise LinkError(self.name, f"link lost: {exc}", hint) from exc

    def _discard_input(self) -> None:
        waiting = self._io(lambda: self._port.in_waiting)
        if waiting:
            self._answered = True  # late, but something is there: the server does answer
            log.debug("%s: discarding %d bytes of stale input", self.name, waiting)
        self._io(self._port.reset_input_buffer)

    def _write(self, line: bytes) -> None:
        self.stats.requests += 1
        self._io(lambda: self._port.write(line))

    def _read_line(self, until: float, letter: str, started: float) -> bytes:
        """Bytes up to and including the first `\\n`, or a ReplyError once `until` has passed.

        `started`: when the request was written, for the timeout's message."""
        line = bytearray()
        while b"\n" not in line:
            if len(line) > MAX_REPLY:
                raise MalformedReply(letter, "no end of line", bytes(line[:80]))
            if self.clock.monotonic() >= until:
                if line:  # what has arrived meanwhile may complete the line (`$` then `\r\n`)
                    line += self._io(lambda: self._port.read(self._port.in_waiting or 0))
                if b"\n" in line:
                    break
                if line:
                    raise MalformedReply(letter, "truncated (no end of line before the timeout)", bytes(line))
                raise ReplyTimeout(letter, f"within {max(0.0, until - started):.2f} s")
            waiting = self._io(lambda: self._port.in_waiting)
            line += self._io(functools.partial(self._port.read, max(1, waiting)))
        self._answered = True
        return bytes(line[: line.index(b"\n") + 1])  # anything after it is flushed before the next request

    def _exchange(self, request: bytes, letter: str, until: float) -> Reply:
        self._discard_input()  # a late reply to an earlier request must not be read as this one's
        sent_at = self.clock.monotonic()
        self._write(request)
        line = self._read_line(until, letter, sent_at)
        self._check_echo(request, line)
        return protocol.parse_reply(line, letter)

    def request(self, line: bytes, expect: type[R], deadline: float | None = None, retries: int | None = None) -> R:
        """Send one encoded request and return its parsed reply, retrying a failed attempt afresh.

        Each attempt waits at most `timeout`, and never past `deadline` (an instant of `self.clock`).
        `retries=None`: as many as the deadline allows, none without a deadline. ReplyErrors are
        retried, LinkErrors are not. Every request this driver sends is idempotent (speeds are absolute,
        I resets to 0), so a retry after a lost reply never does anything twice.
        """
        letter = chr(line[0])
        allowed = retries if retries is not None else (0 if deadline is None else math.inf)
        attempt = 0
        previous: ReplyError | None = None  # the last full attempt's failure
        while True:
            until = self.clock.monotonic() + self.timeout
            if deadline is not None:
                until = min(until, deadline)
            cut_short = until - self.clock.monotonic() < self.timeout  # by the deadline
            try:
                if until <= self.clock.monotonic():
                    raise ReplyTimeout(letter, "the deadline has passed")
                reply = self._exchange(line, letter, until)
                assert isinstance(reply, expect), reply  # parse_reply's shape is fixed per letter
                return reply
            except ReplyError as exc:
                exc.port = self.name
                if isinstance(exc, ReplyTimeout) and not self._answered:
                    exc.detail = f"{exc.detail}; {NEVER_ANSWERED}"
                self.stats.errors += 1
                self.stats.last_error = str(exc)
                if attempt >= allowed or (deadline is not None and self.clock.monotonic() >= deadline):
                    log.info("%s: giving up on %s: %s", self.name, letter, exc)
                    if cut_short and isinstance(exc, ReplyTimeout) and previous is not None:
                        # The deadline, not the robot, ended the last attempt: the one before says why.
                        raise previous from None
                    raise
                log.info("%s: retrying %s after: %s", self.name, letter, exc)
                previous = exc
            except LinkError as exc:  # counted too: a dropped link is the run's last error
                self.stats.errors += 1
                self.stats.last_error = str(exc)
                raise
            attempt += 1
            self.stats.retries += 1

    # --- the robot's commands -------------------------------------------------------------------

    def version(self, deadline: float | None = None, retries: int | None = None) -> Version:
        return self.request(protocol.encode_version(), Version, deadline, retries)

    def battery(self, index: int = 0, deadline: float | None = None, retries: int | None = None) -> int | float:
        """Battery value `index` (0 voltage mV, 1 current mA, ..., 4 temperature °C, 5 remaining %)."""
        value = self.request(protocol.encode_battery(index), Battery, deadline, retries).value
        if isinstance(value, float) != (index == protocol.TEMPERATURE_INDEX):
            raise MalformedReply("V", f"battery value {value!r} has the wrong form for index {index}")
        return value

    def reset_encoders(self, deadline: float | None = None, retries: int | None = None) -> None:
        self.request(protocol.encode_reset_encoders(), protocol.Ack, deadline, retries)

    def read_encoders(self, deadline: float | None = None, retries: int | None = None) -> WheelPair:
        """Encoder counts (left, right), int32 pulses: take differences with protocol.encoder_delta."""
        return self.request(protocol.encode_read_encoders(), WheelPair, deadline, retries)

    def read_speeds(self, deadline: float | None = None, retries: int | None = None) -> WheelPair:
        """Measured wheel speeds (left, right), speed units."""
        return self.request(protocol.encode_read_speeds(), WheelPair, deadline, retries)

    def set_speeds(
        self, left: int, right: int, deadline: float | None = None, retries: int | None = None
    ) -> tuple[int, int]:
        """Command wheel speeds in speed units, each clamped to ±max_speed; returns what was sent."""
        sent = (
            protocol.clamp_speed(protocol.as_int(left, "wheel speeds"), self.max_speed),
            protocol.clamp_speed(protocol.as_int(right, "wheel speeds"), self.max_speed),
        )
        self.request(protocol.encode_set_speeds(*sent), protocol.Ack, deadline, retries)
        return sent

    def stop(self, deadline: float | None = None, retries: int | None = None) -> None:
        """D,0,0: the robot has no watchdog and keeps its last speed until told otherwise."""
        self.set_speeds(0, 0, deadline, retries)

    def set_ultrasound(self, mask: int, deadline: float | None = None, retries: int | None = None) -> None:
        self.request(protocol.encode_ultrasound(mask), protocol.Ack, deadline, retries)

    def motor_init(self, deadline: float | None = None, retries: int | None = None) -> None:
        self.request(protocol.encode_motor_init(), protocol.Ack, deadline, retries)

    # --- lifetime -------------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return bool(self._port.is_open)

    def close(self, stop: bool = True) -> bool:
        """Close the port, first sending D,0,0 once (best effort) unless `stop=False`.

        Returns True if the robot acknowledged the stop. Safe to call twice.
        """
        stopped = False
        if stop and self.is_open:
            try:
                self.stop()
                stopped = True
            except KheperaError as exc:
                log.info("%s: D,0,0 at close not acknowledged: %s", self.name, exc)
        try:
            self._port.close()
        except (serial.SerialException, OSError, TermiosError):
            pass
        return stopped

    def __enter__(self) -> Khepera4:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Khepera4({self.name!r}, max_speed={self.max_speed}, timeout={self.timeout})"
