"""Ctrl-C, SIGTERM and SIGHUP during a run: turned into one clean way out that stops the robot."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator
from typing import Any

# SIGHUP too: an ssh session to the lab PC that drops must not leave the robot running.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class Interrupts:
    """Ctrl-C, SIGTERM and SIGHUP during a run: while armed, the first one is recorded in `requested`
    and disarms; disarmed, they are ignored. The loop polls `stop_requested()` at each step boundary and
    ends the run there, stopping the robot.

    The handler raises nothing: an asynchronous KeyboardInterrupt can land between any two bytecodes,
    for example just before the final D,0,0, and skip it. Polling costs at most one step of latency
    (sleeps and serial reads resume after the handler, PEP 475). Once disarmed, a second Ctrl-C or a
    SIGTERM after a Ctrl-C cannot cut short the way out either: ignored means SIG_IGN, not a Python
    handler, because the interpreter resets Python handlers to the default as it exits.
    """

    def __init__(self) -> None:
        self.armed = False
        self.requested: int | None = None  # the first stop signal received while armed
        self._previous: dict[int, Any] | None = None

    def _handle(self, signum: int, frame: Any) -> None:
        if self.armed:
            self.requested = signum
            self.disarm()

    def stop_requested(self) -> bool:
        return self.requested is not None

    def install(self) -> bool:
        """Take over the stop signals, armed; False if already done, or not on the main thread."""
        if self._previous is not None:
            self.arm()
            return False
        try:
            self._previous = {sig: signal.signal(sig, self._handle) for sig in STOP_SIGNALS}
        except ValueError:  # not the main thread (tests): leave signals alone
            return False
        self.armed = True
        self.requested = None
        return True

    def arm(self) -> None:
        self._set(self._handle)
        self.armed = self._previous is not None

    def disarm(self) -> None:
        self.armed = False
        self._set(signal.SIG_IGN)

    def _set(self, handler: Any) -> None:
        if self._previous is not None:
            for sig in STOP_SIGNALS:
                signal.signal(sig, handler)

    def restore(self) -> None:
        if self._previous is not None:
            for sig, handler in self._previous.items():
                signal.signal(sig, handler)
            self._previous = None
        self.armed = False

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Armed inside; the previous handlers back afterwards, unless someone installed them earlier
        (the CLI does, for good: once a run has ended, its process only exits)."""
        mine = self.install()
        try:
            yield
        finally:
            if mine:
                self.restore()


interrupts = Interrupts()
