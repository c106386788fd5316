"""Fault injection for the mock robot: what a flaky Bluetooth link and a real robot do to a client.

All link faults are decided here, per request, from seeded random streams: with the same `seed`, the
same options and the same requests, a run misbehaves the same way. Each fault draws from its own stream,
so switching one fault on does not change when another strikes. The physical faults (motor lag, slip)
are parameters of the kinematics; they are parsed with the rest here.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

# Bytes that never occur in a valid reply: a garbled reply is always detectable by the client.
# (Corruption that yields another valid reply, e.g. a flipped digit, is not emulated.)
_GARBAGE = b"#%&*?~\x00\x7f\xff"


@dataclass(frozen=True)
class FaultConfig:
    seed: int = 0
    drop_after_requests: int | None = None  # answer this many requests, close the device on the next
    drop_after_seconds: float | None = None  # close the device this long after start
    stall_after_requests: int | None = None  # answer this many requests, then none (device stays open)
    garble: float = 0.0  # probability that a reply is garbled
    truncate: float = 0.0  # probability that a reply is cut short, without its end of line
    error_rate: float = 0.0  # probability that a request is answered `$` (and not executed)
    latency_ms: float = 0.0  # fixed reply delay
    jitter_ms: float = 0.0  # plus a uniform random delay in [0, jitter]
    ignore_first: bool = False  # the first request of a connection gets no reply (the real quirk)
    motor_lag: float = 0.0  # s: first-order lag of wheel speed to command
    slip: float = 0.0  # encoders over-report ground travel by this fraction

    def validate(self) -> None:
        for name in ("garble", "truncate", "error_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} is a probability in [0, 1]")
        for name in ("latency_ms", "jitter_ms", "motor_lag", "slip", "drop_after_seconds"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--{name.removesuffix('_ms').replace('_', '-')} must be >= 0")
        for name in ("drop_after_requests", "stall_after_requests"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0")


@dataclass(frozen=True)
class Plan:
    """What happens to one request."""

    execute: bool = True  # the robot acts on it
    answer: bool = True  # a reply is written
    error: bool = False  # the reply is `$`
    delay: float = 0.0  # s before the reply
    drop: bool = False  # close the device after this request
    fault: str | None = None  # name of the fault, for the log


class Faults:
    """Per-request fault decisions; `start` is the time.monotonic() of the mock's start."""

    def __init__(self, config: FaultConfig, start: float) -> None:
        self.config = config
        self.start = start
        self.requests = 0  # requests seen since start, all connections
        self.dropped = False
        self._fresh_connection = True
        self._streams = {
            name: random.Random(f"{config.seed}:{name}") for name in ("error", "garble", "truncate", "jitter")
        }

    def _chance(self, name: str, probability: float) -> bool:
        # Always draw, so each stream advances once per request whatever the other faults do.
        return self._streams[name].random() < probability

    def new_connection(self) -> None:
        self._fresh_connection = True

    def drop_time(self) -> float | None:
        """When the device must close regardless of traffic (None: never, or already dropped)."""
        if self.dropped or self.config.drop_after_seconds is None:
            return None
        return self.start + self.config.drop_after_seconds

    def plan(self) -> Plan:
        c = self.config
        self.requests += 1
        first, self._fresh_connection = self._fresh_connection, False
        error = self._chance("error", c.error_rate)
        delay = (c.latency_ms + self._streams["jitter"].uniform(0.0, c.jitter_ms)) / 1000.0
        # The drop strikes when request N+1 arrives: closing right after reply N would hang up the
        # pty before the client read that reply (a hangup flushes the slave's input).
        if c.drop_after_requests is not None and self.requests > c.drop_after_requests:
            return Plan(execute=False, answer=False, drop=True, fault="drop")
        if c.stall_after_requests is not None and self.requests > c.stall_after_requests:
            return Plan(execute=False, answer=False, fault="stall")
        if c.ignore_first and first:
            return Plan(execute=False, answer=False, fault="ignore-first")
        if error:
            return Plan(execute=False, error=True, delay=delay, fault="error")
        return Plan(delay=delay)

    def corrupt(self, reply: bytes) -> tuple[bytes, str | None]:
        """The reply as it reaches the client, and the fault's name if it was damaged."""
        garble = self._chance("garble", self.config.garble)
        truncate = self._chance("truncate", self.config.truncate)
        if garble:
            rng = self._streams["garble"]
            body = bytearray(reply.removesuffix(b"\r\n"))
            body[rng.randrange(len(body))] = rng.choice(_GARBAGE)
            return bytes(body) + b"\r\n", "garble"
        if truncate:
            # Keep at least one byte, never the final \n: the client gets a line without an end.
            return reply[: self._streams["truncate"].randrange(1, len(reply) - 1)], "truncate"
        return reply, None
