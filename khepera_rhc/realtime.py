"""Real-time scheduling for a run's control-loop thread, where the operating system allows it.

On a busy PC the loop's wake-ups, the reading of a reply and the writing of a command come late by
whatever the scheduler gives the other processes first: 10-70 ms with three CPU-bound processes on two
cores, enough to push a reading past its step (docs/delay.md). Under SCHED_FIFO the loop runs as soon as
its sleep or its read ends. Only the thread that steps the robot is raised, only while it steps (not
while connecting or writing the summary), children it starts (the mock) do not inherit it
(SCHED_RESET_ON_FORK), and it is given back afterwards. The loop sleeps most of each step (about 2 ms
of computation in 150 ms), and Linux keeps 5 % of every second for other work whatever a real-time
thread does.

Linux lets root, or a user whose RLIMIT_RTPRIO allows the level (e.g. `@lab - rtprio 20` in
/etc/security/limits.d/), raise a thread; anyone else runs at normal priority, and the summary's
`priority` says which it was.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

PRIORITY = 20  # SCHED_FIFO level: above every normal process, below the kernel's interrupt threads (50)
NORMAL = "normal"


@contextlib.contextmanager
def realtime(enabled: bool = True, priority: int = PRIORITY) -> Iterator[str]:
    """The calling thread at SCHED_FIFO `priority` for the block, back to its own policy after. Yields what
    it runs at: "SCHED_FIFO 20", or "normal" with the reason it is not raised."""
    if not enabled:
        yield f"{NORMAL} (--no-realtime)"
        return
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:  # not Linux
        yield f"{NORMAL} (no real-time scheduling on this system)"
        return
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        setter(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except OSError as exc:  # EPERM: neither root nor an rtprio limit that allows it
        yield f"{NORMAL} (real-time priority not permitted: {exc.strerror or exc}; see docs/delay.md)"
        return
    try:
        yield f"SCHED_FIFO {priority}"
    finally:
        with contextlib.suppress(OSError):
            setter(0, before[0], before[1])
