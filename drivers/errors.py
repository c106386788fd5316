"""Typed errors of the serial link to a Khepera IV.

Two families, because the control loop treats them differently:

- `LinkError`: the device cannot be opened or the link itself failed (I/O error, device gone).
  Retrying the request is pointless; the run has lost its robot.
- `ReplyError` and its subclasses: one request got no usable reply. The link still works and a fresh
  request may well succeed, so the driver can retry within the step's time budget.

Every `str()` is one line, fit for the CLI's single-line error report.
"""

from __future__ import annotations


def _one_line(text: str) -> str:
    return " ".join(text.split())


class KheperaError(Exception):
    """Base of every driver error."""


class LinkError(KheperaError):
    """The port cannot be opened, or reading/writing it failed."""

    def __init__(self, port: str, problem: str, hint: str = "") -> None:
        self.port = port
        self.problem = problem
        self.hint = hint
        super().__init__(port, problem, hint)

    def __str__(self) -> str:
        text = f"{self.port}: {self.problem}"
        if self.hint:
            text += f"; check: {self.hint}"
        return _one_line(text)


class LinkTooSlowError(LinkError):
    """The robot answers, but later than the driver's timeout: the link is too slow, not dead."""

    def __init__(self, port: str, round_trip: float) -> None:
        super().__init__(
            port,
            f"link too slow: the robot answers, but a reply took {round_trip * 1000:.0f} ms",
            "a Bluetooth link in range answers within tens of ms: move the robot closer, check for interference",
        )
        self.round_trip = round_trip


class ServerNotRunning(LinkError):
    """The request came back as it was sent: the robot's tty is open and echoing, no kh4server reads it."""

    def __init__(self, port: str, line: bytes) -> None:
        super().__init__(
            port,
            f"kh4server is not running on the robot: the request came back as it was sent (got {line!r})",
            "start kh4server on the robot (ssh to it, run it on the Bluetooth tty), then run ping again",
        )
        self.line = line


class ReplyError(KheperaError):
    """A request got no usable reply; the link is still up, a fresh request may succeed."""

    what = "bad reply"

    def __init__(self, request: str, detail: str = "", line: bytes | None = None) -> None:
        self.request = request  # the request letter, e.g. "R"
        self.detail = detail
        self.line = line  # the raw reply bytes, when there were any
        self.port: str | None = None  # filled in by the device, which knows it
        super().__init__(request, detail, line)

    def __str__(self) -> str:
        where = f"{self.port}: " if self.port else ""
        text = f"{where}{self.what} to {self.request}"
        if self.detail:
            text += f": {self.detail}"
        if self.line is not None:
            text += f" (got {self.line!r})"
        return _one_line(text)


class ReplyTimeout(ReplyError):
    """Nothing came back within the timeout (robot busy, request lost, link stalled)."""

    what = "no reply"


class ErrorReply(ReplyError):
    """The server answered `$`: unknown command or the command failed on the robot."""

    what = "error reply ($)"


class UnexpectedReply(ReplyError):
    """A well-formed reply to another request (typically a late reply to an earlier one)."""

    what = "reply for another request"


class MalformedReply(ReplyError):
    """A truncated or garbled line: no end of line, wrong field count, non-integer, out of range."""

    what = "malformed reply"
