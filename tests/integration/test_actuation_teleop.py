"""Teleop on a real terminal (a pseudo-terminal): arrow keys publish commands, q quits, the terminal is restored."""

from __future__ import annotations

import os
import subprocess
import sys
import termios
import time

from tests.integration.test_actuation import Watch
from tests.procs import REPO


def test_arrow_keys_on_a_tty_publish_commands_and_the_terminal_is_restored(router):
    from shared.bus import open_session

    master, slave = os.openpty()
    before = termios.tcgetattr(slave)
    session = open_session(connect=[router])
    w = Watch(session, ["command"])
    p = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "teleop", "--connect", router, "--rate", "20"],
        cwd=REPO,
        stdin=slave,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        assert w.wait("command", timeout_s=20) is not None
        os.write(master, b"\x1b[C")  # right: roll +0.1
        os.write(master, b"\x1b[C\x1b[B")  # right again, down: pitch -0.1
        assert w.wait("command", lambda m: m.action == (0.2, -0.1), timeout_s=5) is not None
        os.write(master, b" ")
        t = time.monotonic()
        assert w.wait("command", lambda m: m.action == (0.0, 0.0), timeout_s=5, since=t) is not None
        os.write(master, b"q")
        assert p.wait(10) == 0
        assert termios.tcgetattr(slave) == before  # raw mode undone
        assert all(m.source == "teleop" for _, m in w.items("command"))
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
        p.stderr.close()
        for s in w.subs.values():
            s.close()
        session.close()
        os.close(master)
        os.close(slave)
