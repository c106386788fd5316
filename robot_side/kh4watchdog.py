#!/usr/bin/env python
"""kh4watchdog: a watchdog between the robot's Bluetooth tty and an unmodified kh4server.

Runs ON the Khepera IV (standard library only; the same file runs on Python 2.7 and 3):

    python kh4watchdog.py [--device /dev/rfcomm0] [--timeout 0.5] [--server PATH] [--log FILE]

It creates a pseudo-terminal, starts kh4server on it (`PATH PTY`) and forwards every byte both ways
unchanged, as soon as it arrives. It adds three things kh4server lacks:

- when the PC has been silent for --timeout seconds while the last `D` it sent was not `D,0,0` (the PC
  died, crashed, lost power or went out of range), it writes `D,0,0` to kh4server itself and swallows
  the `d` reply;
- when the Bluetooth tty hangs up, it reopens it for the next connection (kh4server, on its own pty,
  never sees the hang-up, so nobody has to restart anything on the robot);
- it answers the request `W`, which kh4server does not define, itself, with `w,<timeout in ms>`, and
  never forwards it: `khepera-rhc ping` says whether the watchdog is there (kh4server alone answers `$`).

A request line is forwarded when its end (`\\r` or `\\n`) arrives: kh4server's canonical tty would not
deliver it earlier anyway, and the watchdog must see a whole line to know a `W` or a `D`.
"""

from __future__ import print_function

import argparse
import errno
import fcntl
import os
import select
import shlex
import signal
import subprocess
import sys
import termios
import time
import tty

monotonic = getattr(time, "monotonic", time.time)  # Python 2.7 has no monotonic clock: wall time then

STOP = b"D,0,0\n"
QUERY = b"W"  # a request letter kh4server does not define (its commands: A B D-V X Z)
REOPEN_POLL = 0.2  # s between attempts to reopen a hung-up Bluetooth tty
RESTART_PAUSE = 1.0  # s before kh4server is started again if it exits
SWALLOW_WINDOW = 1.0  # s: our D,0,0's `d` is looked for this long (kh4server answers in ms)
MAX_LINE = 256  # bytes held without an end of line before they are forwarded anyway
BAUD = termios.B115200


class Log(object):
    def __init__(self, path):
        self.stream = open(path, "a") if path else None

    def __call__(self, message):
        if self.stream is not None:
            self.stream.write("%.3f %s\n" % (time.time(), message))
            self.stream.flush()


def set_blocking(fd, blocking):
    flags = fcntl.fcntl(fd, fcntl.F_GETFL)
    fcntl.fcntl(fd, fcntl.F_SETFL, flags & ~os.O_NONBLOCK if blocking else flags | os.O_NONBLOCK)


def raw_tty(fd):
    """Raw, 115200 baud, no echo: bytes pass untouched."""
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[4] = attrs[5] = BAUD
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


def read_some(fd):
    """What is waiting on fd; None if nothing, b"" if it hung up."""
    try:
        return os.read(fd, 4096)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
            return None
        return b""  # EIO: the other side is gone


def write_all(fd, data):
    while data:
        try:
            written = os.write(fd, data)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                select.select([], [fd], [], 0.01)
                continue
            raise
        data = data[written:]


def is_moving(line):
    """Whether a `D,left,right` request line sets a speed other than zero (C atoi on each argument)."""
    fields = line.strip(b"\r\n").split(b",")[1:3]
    for field in fields:
        digits = field.strip().lstrip(b"+-")
        number = b""
        for i in range(len(digits)):
            if digits[i : i + 1].isdigit():
                number += digits[i : i + 1]
            else:
                break
        if number and int(number) != 0:
            return True
    return False


def split_lines(buffer):
    """(whole lines, each with its end, rest): a line ends at `\\r` or `\\n`."""
    lines = []
    start = 0
    for i in range(len(buffer)):
        if buffer[i : i + 1] in (b"\r", b"\n"):
            lines.append(buffer[start : i + 1])
            start = i + 1
    rest = buffer[start:]
    if len(rest) > MAX_LINE:
        lines.append(rest)
        rest = b""
    return lines, rest


class Watchdog(object):
    def __init__(self, device, timeout, server, log):
        self.device = device
        self.timeout = timeout
        self.server_command = shlex.split(server)
        self.log = log
        self.bluetooth = None  # fd of the Bluetooth tty, None while hung up
        self.from_pc = b""  # bytes of a request line not ended yet
        self.from_server = b""  # bytes of a reply line held while our own D,0,0's `d` is awaited
        self.swallow = 0  # `d` replies to our own D,0,0 still to come
        self.swallow_until = 0.0
        self.moving = False  # the last D forwarded set a speed
        self.last_heard = monotonic()
        self.stopped = False
        self.master, self.slave = os.openpty()
        raw_tty(self.slave)  # no echo before kh4server sets its own mode
        set_blocking(self.master, False)
        self.pty_path = os.ttyname(self.slave)
        self.server = None
        self.server_since = 0.0

    # --- the two ends ---------------------------------------------------------------------------

    def open_bluetooth(self):
        try:
            fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return False
        try:
            raw_tty(fd)
        except termios.error:
            pass  # not a tty (a test's FIFO or socket): bytes pass all the same
        self.bluetooth = fd
        self.from_pc = b""
        self.log("bluetooth tty %s open" % self.device)
        return True

    def hang_up(self):
        self.log("bluetooth tty %s hung up" % self.device)
        try:
            os.close(self.bluetooth)
        except OSError:
            pass
        self.bluetooth = None

    def start_server(self):
        command = self.server_command + [self.pty_path]
        self.server = subprocess.Popen(command, stdin=open(os.devnull), close_fds=True)
        self.server_since = monotonic()
        self.log("started %s (pid %d)" % (" ".join(command), self.server.pid))

    # --- forwarding -----------------------------------------------------------------------------

    def pc_bytes(self, data):
        self.last_heard = monotonic()
        lines, self.from_pc = split_lines(self.from_pc + data)
        out = b""
        for line in lines:
            if line.strip(b"\r\n") == QUERY:
                self.reply_to_pc(("w,%d\r\n" % round(self.timeout * 1000)).encode("ascii"))
                continue
            if line[:1] == b"D":
                self.moving = is_moving(line)
            out += line
        if out:
            write_all(self.master, out)

    def reply_to_pc(self, data):
        if self.bluetooth is not None:
            try:
                write_all(self.bluetooth, data)
            except OSError:
                self.hang_up()

    def server_bytes(self, data):
        if self.swallow and monotonic() > self.swallow_until:  # our `d` never came (flushed): stop looking
            self.swallow = 0
        if not self.swallow:
            data, self.from_server = self.from_server + data, b""
            self.reply_to_pc(data)
            return
        self.from_server += data
        out = b""
        while self.swallow and b"\n" in self.from_server:
            end = self.from_server.index(b"\n") + 1
            line, self.from_server = self.from_server[:end], self.from_server[end:]
            if line.strip(b"\r\n") == b"d":
                self.swallow -= 1
            else:
                out += line
        if not self.swallow:
            out, self.from_server = out + self.from_server, b""
        if out:
            self.reply_to_pc(out)

    def stop_robot(self, why):
        write_all(self.master, STOP)
        self.swallow += 1
        self.swallow_until = monotonic() + SWALLOW_WINDOW
        self.moving = False
        self.log("wrote D,0,0 to kh4server: %s" % why)

    # --- the loop -------------------------------------------------------------------------------

    def run(self):
        self.start_server()
        self.open_bluetooth()
        next_open = monotonic()
        while not self.stopped:
            now = monotonic()
            if self.moving and now - self.last_heard >= self.timeout:
                self.stop_robot("no byte from the PC for %.3f s" % (now - self.last_heard))
            if self.server is not None and self.server.poll() is not None:
                self.log("kh4server exited (%s)" % self.server.returncode)
                self.server = None
            if self.server is None and now - self.server_since >= RESTART_PAUSE:
                self.start_server()
            if self.bluetooth is None and now >= next_open:
                if not self.open_bluetooth():
                    next_open = now + REOPEN_POLL
            fds = [self.master] + ([self.bluetooth] if self.bluetooth is not None else [])
            wait = REOPEN_POLL
            if self.moving:
                wait = max(0.0, min(wait, self.last_heard + self.timeout - now))
            try:
                ready = select.select(fds, [], [], wait)[0]
            except (select.error, OSError) as exc:
                if exc.args and exc.args[0] == errno.EINTR:
                    continue
                raise
            if self.bluetooth is not None and self.bluetooth in ready:
                data = read_some(self.bluetooth)
                if data == b"":
                    self.hang_up()
                    next_open = monotonic() + REOPEN_POLL
                elif data:
                    self.pc_bytes(data)
            if self.master in ready:
                data = read_some(self.master)
                if data:
                    self.server_bytes(data)

    def shut_down(self):
        if self.moving:
            self.stop_robot("the watchdog is stopping")
            time.sleep(0.05)
        if self.server is not None and self.server.poll() is None:
            self.server.terminate()
            try:
                self.server.wait()
            except OSError:
                pass
        self.log("stopped")


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="kh4watchdog.py",
        description="Watchdog between the Bluetooth tty and kh4server: stops the robot when the PC goes silent.",
    )
    parser.add_argument("--device", default="/dev/rfcomm0", help="the Bluetooth serial tty (default /dev/rfcomm0)")
    parser.add_argument("--timeout", type=float, default=0.5, help="s of PC silence before D,0,0 (default 0.5)")
    parser.add_argument(
        "--server",
        default="kh4server",
        help="the kh4server binary (with arguments if any), started as `PATH PTY` (default: kh4server on PATH)",
    )
    parser.add_argument("--log", help="append one line per event to this file")
    args = parser.parse_args(argv)
    if not (0.01 <= args.timeout <= 60.0):
        parser.error("--timeout is in seconds, from 0.01 to 60")
    watchdog = Watchdog(args.device, args.timeout, args.server, Log(args.log))

    def stop(signum, frame):
        watchdog.stopped = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    try:
        watchdog.run()
    finally:
        watchdog.shut_down()
    return 0


if __name__ == "__main__":
    sys.exit(main())
