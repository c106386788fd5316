"""The mock robot's serving loop: a pseudo-terminal or a TCP socket, line framing, faults, the log.

The real server's port is in canonical mode: a request reaches it only when its `\\n` arrives, and
before each reply it discards everything still waiting in its input (tcflush). The pty here is raw
(no echo, no translation), so both are emulated in user space: bytes are buffered until a `\\n`, and
the buffer and the device's pending input are dropped before every reply.
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mock_robot.faults import Faults
from mock_robot.kh4server import ERROR, Kh4Server, request_text

READ_CHUNK = 4096


class Channel(ABC):
    """One open connection to a client, non-blocking."""

    @abstractmethod
    def fileno(self) -> int: ...

    @abstractmethod
    def read(self) -> bytes | None:
        """What is waiting; None if nothing after all, b"" if the client went away."""

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    def discard_input(self) -> None:
        while self.read():
            pass


class PtyChannel(Channel):
    """The master side of a raw pseudo-terminal; clients open the slave (`path`)."""

    def __init__(self, link: Path | None = None) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo of requests back to us, no \r\n translation
        os.set_blocking(self.master, False)  # a client that never reads must not hang us
        # Keeping our own slave fd open means a client closing it is no hangup for the master.
        self.path = os.ttyname(self._slave)
        self.link = link
        self._closed = False
        if link is not None:
            if link.is_symlink():  # a stale link of an earlier run; never replace anything else
                link.unlink()
            link.symlink_to(self.path)

    def fileno(self) -> int:
        return self.master

    def read(self) -> bytes | None:
        try:
            return os.read(self.master, READ_CHUNK)
        except OSError:  # EAGAIN; EIO would mean no slave open, which our own slave fd prevents
            return None

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            pass  # the client's input queue is full: it is not reading, the reply is lost

    def close(self) -> None:
        # Closing the master hangs up the slave: the client's next read or write fails.
        if self._closed:
            return
        self._closed = True
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()


class TcpChannel(Channel):
    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def fileno(self) -> int:
        return self.conn.fileno()

    def read(self) -> bytes | None:
        try:
            return self.conn.recv(READ_CHUNK)
        except BlockingIOError:
            return None
        except OSError:  # reset by the client
            return b""

    def write(self, data: bytes) -> None:
        try:
            self.conn.sendall(data)
        except OSError:
            pass  # the client is gone; its next read tells the loop

    def close(self) -> None:
        self.conn.close()


class RequestLog:
    """One JSON object per request, flushed per line: {"t", "rx", "tx", "pose"[, "fault"]}."""

    def __init__(self, stream: IO[str] | None, start: float) -> None:
        self.stream = stream
        self.start = start

    def write(self, now: float, rx: bytes, tx: bytes | None, pose: list[float], fault: str | None) -> None:
        if self.stream is None:
            return
        entry = {
            "t": round(now - self.start, 9),
            "rx": rx.decode("latin-1"),
            "tx": None if tx is None else tx.removesuffix(b"\r\n").decode("latin-1"),
            "pose": [round(v, 9) for v in pose],
        }
        if fault:
            entry["fault"] = fault
        self.stream.write(json.dumps(entry) + "\n")
        self.stream.flush()


@dataclass
class Session:
    """The request pipeline: framing, faults, the command interpreter, the log."""

    server: Kh4Server
    faults: Faults
    log: RequestLog
    pending: bytearray
    # The mock's time. Wall time for the pty and TCP mock; kh4mock:// (protocol_kh4mock.py) hands in
    # a virtual clock whose sleep jumps ahead, so fault and loop tests run without real-time waits.
    clock: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep

    def feed(self, channel: Channel, data: bytes) -> bool:
        """Handle what arrived; False if the device must now close (a drop fault)."""
        self.pending += data
        while b"\n" in self.pending:
            line, _, rest = bytes(self.pending).partition(b"\n")
            self.pending = bytearray(rest)
            request = request_text(line)
            if not request:
                continue  # the server's line reader returns 0 and nothing is answered
            if not self._serve(channel, request):
                return False
        return True

    def _serve(self, channel: Channel, request: bytes) -> bool:
        now = self.clock()
        plan = self.faults.plan()
        if plan.error:
            reply: bytes | None = ERROR
        else:
            reply = self.server.handle(request, now) if plan.execute else None
        robot = self.server.robot
        robot.advance(now)  # the true pose at the request, answered or not
        if not plan.answer or reply is None:
            self.log.write(now, request, None, list(robot.pose), plan.fault)
            return not plan.drop
        if plan.delay > 0:
            self.sleep(plan.delay)
        sent, damage = self.faults.corrupt(reply)
        # Logged before the reply goes out: a client holding the reply finds its entry in the log.
        self.log.write(now, request, sent, list(robot.pose), plan.fault or damage)
        channel.discard_input()  # tcflush(TCIFLUSH) before every reply
        self.pending.clear()
        channel.write(sent)
        return not plan.drop


class Stopper:
    """SIGINT/SIGTERM set a flag and wake the select loop through a pipe."""

    def __init__(self) -> None:
        self.stopped = False
        self.wake_r, wake_w = os.pipe()
        os.set_blocking(wake_w, False)
        signal.set_wakeup_fd(wake_w)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._stop)

    def _stop(self, signum: int, frame: object) -> None:
        self.stopped = True


def _wait(fds: list[int], until: float | None, stopper: Stopper) -> list[int]:
    timeout = None if until is None else max(0.0, until - time.monotonic())
    try:
        ready, _, _ = select.select([stopper.wake_r, *fds], [], [], timeout)
    except InterruptedError:
        return []
    if stopper.wake_r in ready:
        os.read(stopper.wake_r, 512)
    return [fd for fd in ready if fd != stopper.wake_r]


def _drop(channel: Channel, session: Session) -> None:
    channel.close()
    session.faults.dropped = True


def serve_pty(channel: PtyChannel, session: Session, stopper: Stopper) -> None:
    """Serve until stopped. After a drop the pty is gone for good; the process waits for its signal."""
    is_open = True
    while not stopper.stopped:
        drop_at = session.faults.drop_time()
        ready = _wait([channel.master] if is_open else [], drop_at, stopper)
        if is_open and drop_at is not None and time.monotonic() >= drop_at:
            _drop(channel, session)
            is_open = False
        elif ready:
            data = channel.read()
            if data is None:
                time.sleep(0.01)  # readable but nothing to read: do not spin
            elif data and not session.feed(channel, data):
                _drop(channel, session)
                is_open = False


def serve_tcp(listener: socket.socket, session: Session, stopper: Stopper) -> None:
    """One client at a time; after it leaves (or is dropped) the next one is accepted."""
    client: TcpChannel | None = None
    while not stopper.stopped:
        drop_at = session.faults.drop_time() if client else None
        ready = _wait([client.fileno() if client else listener.fileno()], drop_at, stopper)
        if client is not None and drop_at is not None and time.monotonic() >= drop_at:
            _drop(client, session)
            client = None
        elif client is None and ready:
            client = TcpChannel(listener.accept()[0])
            session.pending.clear()
            session.faults.new_connection()
        elif client is not None and ready:
            data = client.read()
            if data == b"":
                client.close()
                client = None
            elif data and not session.feed(client, data):
                _drop(client, session)
                client = None
    if client is not None:
        client.close()
