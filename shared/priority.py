"""Nice values that mean what they say under Linux's autogroup scheduling.

With autogroup (``/proc/sys/kernel/sched_autogroup_enabled``, on by default in
Debian's and Ubuntu's kernels) the scheduler first shares the CPU between
*sessions*, and a process's nice value only weighs it against the processes of
its own session. The launcher starts every service in a session of its own (so
Ctrl-C reaches the launcher only), and a sweep's runs lead theirs: a dashboard
at nice 10 or a learning run at nice 19 would then get as much CPU as the
learner's control loop. A niced process that leads its session therefore gives
the session's autogroup its own nice value, which the kernel lets any process do
for its own session (it may lower its priority, not raise it).
"""

from __future__ import annotations

import os
from pathlib import Path

PROC = Path("/proc")


def parse_autogroup(text: str) -> int | None:
    """The nice value in a ``/proc/PID/autogroup`` line (``/autogroup-42 nice 0``), or None."""
    parts = text.split()
    if len(parts) == 3 and parts[1] == "nice":
        try:
            return int(parts[2])
        except ValueError:
            return None
    return None


def follow_nice(pid: int = 0, proc: Path = PROC) -> int | None:
    """Give a niced session leader's autogroup its nice value; returns the value set, or None if nothing was.

    Nothing is done for a process at nice 0 or below, one that does not lead its session (its
    autogroup holds others, a terminal's shell say), on a kernel without autogroups, or where
    the autogroup is already at least as nice.
    """
    pid = pid or os.getpid()
    try:
        nice = os.getpriority(os.PRIO_PROCESS, pid)
        if nice <= 0 or os.getsid(pid) != pid:
            return None
        path = proc / str(pid) / "autogroup"
        current = parse_autogroup(path.read_text())
        if current is None or current >= nice:
            return None
        path.write_text(str(nice))
    except OSError:  # no such process, no autogroup file, or not ours to change
        return None
    return nice
