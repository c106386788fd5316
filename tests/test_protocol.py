"""drivers.protocol: request encoding, reply parsing and counter arithmetic, on real bytes."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import protocol
from drivers.errors import ErrorReply, MalformedReply, ReplyError, UnexpectedReply
from drivers.protocol import Ack, Battery, Values, Version, WheelPair, encode, encoder_delta, parse_reply

GRAMMAR = re.compile(rb"^[A-Z](,-?\d{1,9})*\n$")


# --- requests ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line, expected",
    [
        (protocol.encode_version(), b"B\n"),
        (protocol.encode_set_speeds(120, -40), b"D,120,-40\n"),
        (protocol.encode_set_speeds(0, 0), b"D,0,0\n"),
        (protocol.encode_read_speeds(), b"E\n"),
        (protocol.encode_read_encoders(), b"R\n"),
        (protocol.encode_reset_encoders(), b"I\n"),
        (protocol.encode_motor_init(), b"M\n"),
        (protocol.encode_ultrasound(0), b"U,0\n"),
        (protocol.encode_ultrasound(31), b"U,31\n"),
        (protocol.encode_battery(0), b"V,0\n"),
        (protocol.encode_battery(5), b"V,5\n"),
        (encode("K", 1, 2, 3, 4, 5, 6, 7, 8, 9), b"K,1,2,3,4,5,6,7,8,9\n"),
        (encode("D", np.int64(-7), np.int32(3)), b"D,-7,3\n"),  # numpy integers are integers
        (encode("F", 999999999, -99999999), b"F,999999999,-99999999\n"),  # 9 characters each
    ],
)
def test_encoders_produce_exact_bytes(line: bytes, expected: bytes) -> None:
    assert line == expected


@pytest.mark.parametrize("bad", [1.0, 12.7, True, False, "12", None, np.float64(3.0)])
def test_encode_refuses_non_integers(bad: object) -> None:
    with pytest.raises(TypeError):
        encode("D", bad, 0)


@pytest.mark.parametrize("letter", ["d", "", "DD", "1", "$", "É", 68])
def test_encode_refuses_bad_letters(letter: object) -> None:
    with pytest.raises(ValueError):
        encode(letter, 1)  # type: ignore[arg-type]


def test_encode_limits() -> None:
    with pytest.raises(ValueError, match="characters"):
        encode("D", 1234567890)  # 10 characters overflow the server's char[10]
    with pytest.raises(ValueError, match="characters"):
        encode("D", -123456789)  # the sign counts
    with pytest.raises(ValueError, match="at most 16"):
        encode("K", *range(17))
    with pytest.raises(ValueError, match="line"):
        encode("K", *([-99999999] * 16))  # 16 valid arguments, but 146 characters
    with pytest.raises(ValueError):
        protocol.encode_battery(8)


@given(
    letter=st.sampled_from("ABCDEFGHIJKLMNOPQRSTUVWXYZ"),
    args=st.lists(st.integers(-(10**9), 10**9), max_size=18),
)
def test_every_encoded_line_is_valid_kh4server_grammar(letter: str, args: list[int]) -> None:
    try:
        line = encode(letter, *args)
    except ValueError:
        too_long = any(len(str(a)) > 9 for a in args) or len(args) > 16
        assert too_long or len(",".join([letter, *map(str, args)])) + 1 >= 82
        return
    assert GRAMMAR.match(line), line
    assert len(line) < 82
    fields = line[2:-1].split(b",") if args else []
    assert line[:1] == letter.encode() and [int(f) for f in fields] == args


# --- replies ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "line, letter, expected",
    [
        (b"b,C,2\r\n", "B", Version("C", 2)),
        (b"e,100,-100\r\n", "E", WheelPair(100, -100)),
        (b"e,32767,-32768\r\n", "E", WheelPair(32767, -32768)),
        (b"r,2147483647,-2147483648\r\n", "R", WheelPair(2**31 - 1, -(2**31))),
        (b"r,0,0\n", "R", WheelPair(0, 0)),  # a bare \n is accepted too
        (b"v,7412\r\n", "V", Battery(7412)),
        (b"v,-243\r\n", "V", Battery(-243)),
        (b"v,31.5\r\n", "V", Battery(31.5)),
        (b"d\r\n", "D", Ack("d")),
        (b"i\r\n", "I", Ack("i")),
        (b"m\r\n", "M", Ack("m")),
        (b"u\r\n", "U", Ack("u")),
        (b"g,1000,1000,0,0,1000\r\n", "G", Values("g", (1000, 1000, 0, 0, 1000))),
    ],
)
def test_parse_reply(line: bytes, letter: str, expected: object) -> None:
    reply = parse_reply(line, letter)
    assert reply == expected
    assert type(reply) is type(expected)
    if isinstance(expected, Battery):  # 31.5 is a float, 7412 an int: the form is part of the value
        assert type(reply.value) is type(expected.value)  # type: ignore[union-attr]


def test_version_text() -> None:
    assert str(parse_reply(b"b,C,2\r\n", "B")) == "C.2"


def test_dollar_is_an_error_reply() -> None:
    with pytest.raises(ErrorReply) as info:
        parse_reply(b"$\r\n", "D")
    assert info.value.request == "D" and info.value.line == b"$\r\n"


@pytest.mark.parametrize(
    "line, letter",
    [(b"e,1,2\r\n", "R"), (b"d\r\n", "I"), (b"r,1,2\r\n", "E"), (b"b,C,2\r\n", "V")],
)
def test_reply_for_another_request(line: bytes, letter: str) -> None:
    with pytest.raises(UnexpectedReply):
        parse_reply(line, letter)


@pytest.mark.parametrize(
    "line, letter, why",
    [
        (b"r,12,34", "R", "truncated"),  # no end of line
        (b"r,12,3", "R", "truncated"),
        (b"", "R", "truncated"),
        (b"\r\n", "R", "reply letter"),
        (b"r,1\r\n", "R", "expected 2"),
        (b"r,1,2,3\r\n", "R", "expected 2"),
        (b"r\r\n", "R", "expected 2"),
        (b"r,\r\n", "R", "expected 2"),
        (b"r,1,\r\n", "R", "not an integer"),
        (b"r,1,x\r\n", "R", "not an integer"),
        (b"r,+1,2\r\n", "R", "not an integer"),
        (b"r, 1,2\r\n", "R", "not an integer"),
        (b"r,1.5,2\r\n", "R", "not an integer"),
        (b"r,2147483648,0\r\n", "R", "out of range"),
        (b"r,0,-2147483649\r\n", "R", "out of range"),
        (b"e,32768,0\r\n", "E", "out of range"),
        (b"e,0,-32769\r\n", "E", "out of range"),
        (b"d,1\r\n", "D", "expected 0"),
        (b"b,3,2\r\n", "B", "uppercase letter"),
        (b"b,C\r\n", "B", "expected 2"),
        (b"b,C,x\r\n", "B", "not an integer"),
        (b"v\r\n", "V", "expected 1"),
        (b"v,7.4.1\r\n", "V", "not an integer"),
        (b"r#12,34\r\n", "R", "reply letter"),
        (b"R,1,2\r\n", "R", "reply letter"),  # uppercase is a request, not a reply
        (b"\xffr,1,2\r\n", "R", "ASCII"),
        (b"r,1,\xb2\r\n", "R", "ASCII"),
        (b"$$\r\n", "R", "reply letter"),
    ],
)
def test_malformed_replies(line: bytes, letter: str, why: str) -> None:
    with pytest.raises(MalformedReply, match=why) as info:
        parse_reply(line, letter)
    assert info.value.line == line
    assert "\n" not in str(info.value)


def test_reply_errors_are_one_family() -> None:
    for cls in (ErrorReply, UnexpectedReply, MalformedReply):
        assert issubclass(cls, ReplyError)


def test_parse_reply_refuses_unknown_request_letters() -> None:
    with pytest.raises(ValueError):
        parse_reply(b"q\r\n", "Q")


# --- an echoing tty: the request itself comes back (no kh4server) -----------------------------


@pytest.mark.parametrize(
    "request_line, line",
    [
        (b"B\n", b"B\r\n"),  # a robot tty in its default mode: echo, and \n sent as \r\n
        (b"B\n", b"B\n"),  # a raw echo, as loop:// gives
        (b"D,120,-40\n", b"D,120,-40\r\n"),
        (b"R\n", b"R\r\r\n"),
    ],
)
def test_an_echo_is_recognised(request_line: bytes, line: bytes) -> None:
    assert protocol.is_echo(request_line, line)


@pytest.mark.parametrize(
    "request_line, line",
    [
        (b"B\n", b"b,C,2\r\n"),  # the real reply
        (b"D,120,-40\n", b"d\r\n"),
        (b"B\n", b"$\r\n"),
        (b"B\n", b"B"),  # no end of line yet: not a whole echo
        (b"D,120,-40\n", b"D,120,-4\r\n"),
        (b"B\n", b"\r\n"),
    ],
)
def test_a_reply_is_no_echo(request_line: bytes, line: bytes) -> None:
    assert not protocol.is_echo(request_line, line)


# --- counters ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "new, old, delta",
    [
        (100, 40, 60),
        (40, 100, -60),
        (-(2**31) + 5, 2**31 - 6, 11),  # forward across the wrap
        (2**31 - 6, -(2**31) + 5, -11),  # backward across it
        (-(2**31), 2**31 - 1, 1),
        (0, 0, 0),
    ],
)
def test_encoder_delta(new: int, old: int, delta: int) -> None:
    assert encoder_delta(new, old) == delta


@given(start=st.integers(-(2**31), 2**31 - 1), step=st.integers(-(2**31) + 1, 2**31 - 1))
def test_encoder_delta_recovers_any_step_across_wrap(start: int, step: int) -> None:
    assert encoder_delta(protocol.wrap_int32(start + step), start) == step


def test_wraps() -> None:
    assert protocol.wrap_int32(2**31) == -(2**31)
    assert protocol.wrap_int16(32768) == -32768
    assert protocol.wrap_int16(-32769) == 32767
    limit = protocol.FIRMWARE_MAX_SPEED
    assert protocol.clamp_speed(5000, limit) == limit and protocol.clamp_speed(-5000, limit) == -limit
    assert protocol.clamp_speed(limit - 1, limit) == limit - 1
