"""Emulation of kh4server's command interpreter: one request line in, one reply out.

Faithful to the server's C code where it matters to a client: the line reader keeps at most 82
characters and stops at the first `\\r` or `\\n`; arguments start at the third character (the second,
normally `,`, is skipped whatever it is), are split with strtok (empty fields vanish), copied into
contiguous char[10] cells (a longer argument runs into the next cell) and read with atoi; an unknown
or lowercase command letter gets `$`.
"""

from __future__ import annotations

from collections.abc import Callable

from drivers.protocol import wrap_int16
from mock_robot.kinematics import WheelRobot

MAX_LINE = 82
MAX_ARGS = 16
ARG_CELL = 10  # bytes per argument buffer: 9 characters and the NUL
ERROR = b"$\r\n"
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
_SPACE = b" \t\n\v\f\r"

# Plausible battery readings for V,0..7 (index 4, the temperature, is sent with one decimal).
BATTERY = {0: "7412", 1: "-243", 2: "-238", 3: "1187", 4: "31.5", 5: "86", 6: "0", 7: "0"}
VERSION = ("C", 2)
PROXIMITY = (12, 9, 15, 11, 8, 10, 13, 9, 980, 1012, 1003, 995)  # 8 side sensors, 4 ground sensors
AMBIENT = (3978, 3981, 3975, 3990, 3986, 3979, 3983, 3977, 3995, 3992, 3996, 3994)
NO_ECHO = 1000  # cm: an ultrasound sensor that hears nothing
US_SENSORS = 5


def request_text(line: bytes) -> bytes:
    """What the server's line reader keeps of one delivered line."""
    text = line[:MAX_LINE]
    for end in (b"\r", b"\n"):
        text = text.split(end, 1)[0]
    return text


def c_atoi(text: bytes) -> int:
    """C atoi as on the robot: (int) strtol(text, NULL, 10) with a 32-bit long (it saturates)."""
    i = 0
    while i < len(text) and text[i] in _SPACE:
        i += 1
    sign = 1
    if i < len(text) and text[i] in b"+-":
        sign = -1 if text[i] == ord("-") else 1
        i += 1
    start = i
    while i < len(text) and 48 <= text[i] <= 57:
        i += 1
    value = sign * int(text[start:i]) if i > start else 0
    return max(INT32_MIN, min(INT32_MAX, value))


def split_args(request: bytes) -> list[bytes]:
    """The argument strings the server's handlers see (an empty list when there are none)."""
    if len(request) <= 2:
        return []  # the server then reads an unset count and stale cells: "garbage", here nothing
    tokens = [t for t in request[2:].split(b",") if t][:MAX_ARGS]
    cells = bytearray(ARG_CELL * MAX_ARGS + MAX_LINE)  # strcpy does not stop at a cell's end
    for i, token in enumerate(tokens):
        cells[i * ARG_CELL : i * ARG_CELL + len(token) + 1] = token + b"\0"
    return [bytes(cells[i * ARG_CELL :]).split(b"\0", 1)[0] for i in range(len(tokens))]


def reply(letter: str, *values: object) -> bytes:
    return ",".join([letter, *map(str, values)]).encode("ascii") + b"\r\n"


Handler = Callable[[list[bytes], float], bytes]


class Kh4Server:
    """The command set, acting on a WheelRobot. `now` is time.monotonic() at the request."""

    def __init__(self, robot: WheelRobot) -> None:
        self.robot = robot
        self.ultrasound_mask = 0b11111
        self._handlers: dict[int, Handler] = {
            ord(letter): handler
            for letter, handler in {
                "B": lambda args, now: reply("b", *VERSION),
                "D": self._set_speeds,
                "E": lambda args, now: reply("e", *robot.measured_speeds(now)),
                "F": self._stopping("f"),  # position mode: not emulated, the wheels stop
                "G": self._ultrasound,
                "H": lambda args, now: reply("h"),  # PID gains: accepted, no effect
                "I": self._reset_encoders,
                "J": lambda args, now: reply("j"),  # speed profile: accepted, no effect
                "K": lambda args, now: reply("k") if len(args) == 9 else ERROR,
                "L": self._stopping("l"),  # open-loop PWM: not emulated, the wheels stop
                "M": self._stopping("m"),  # motor controller re-initialised, idle mode
                "N": lambda args, now: reply("n", *PROXIMITY),
                "O": lambda args, now: reply("o", *AMBIENT),
                "P": lambda args, now: reply("p"),  # position margin: accepted, no effect
                "R": lambda args, now: reply("r", *robot.encoders(now)),
                "S": lambda args, now: reply("s", *([0] * 30)),  # gyroscope placeholder: at rest
                "T": lambda args, now: reply("t", *([0, 0, 1000] * 10)),  # accelerometer placeholder
                "U": self._set_ultrasound,
                "V": self._battery,
                "Z": self._reset_micro,
            }.items()
        }

    def handle(self, request: bytes, now: float) -> bytes:
        """The reply to one non-empty request as `request_text` returned it."""
        handler = self._handlers.get(request[0])
        return handler(split_args(request), now) if handler else ERROR

    @staticmethod
    def _arg(args: list[bytes], index: int) -> int:
        # The server never checks the count for D, F, L, ...: a missing argument reads as garbage.
        return c_atoi(args[index]) if index < len(args) else 0

    def _set_speeds(self, args: list[bytes], now: float) -> bytes:
        self.robot.set_command(self._arg(args, 0), self._arg(args, 1), now)
        return reply("d")

    def _stopping(self, letter: str) -> Handler:
        def handle(args: list[bytes], now: float) -> bytes:
            self.robot.set_command(0, 0, now)
            return reply(letter)

        return handle

    def _reset_encoders(self, args: list[bytes], now: float) -> bytes:
        self.robot.reset_encoders(now)
        return reply("i")

    def _reset_micro(self, args: list[bytes], now: float) -> bytes:
        # A reset motor microcontroller comes back stopped with its counters at zero (inferred).
        self.robot.set_command(0, 0, now)
        self.robot.reset_encoders(now)
        return reply("z")

    def _set_ultrasound(self, args: list[bytes], now: float) -> bytes:
        self.ultrasound_mask = self._arg(args, 0)
        return reply("u")

    def _ultrasound(self, args: list[bytes], now: float) -> bytes:
        return reply("g", *(NO_ECHO if self.ultrasound_mask >> i & 1 else 0 for i in range(US_SENSORS)))

    def _battery(self, args: list[bytes], now: float) -> bytes:
        if len(args) != 1:
            return ERROR
        value = BATTERY.get(wrap_int16(c_atoi(args[0])))  # the server stores the index in a short
        return reply("v", value) if value is not None else ERROR
