"""Stopping a child process: SIGTERM first, its whole process group killed when it does not listen."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from shared.process import stop_process

STUBBORN = "import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); " \
           "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); print(c.pid, flush=True); " \
           "time.sleep(60)"


def _running(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has ended; only its parent (now init) has yet to reap it


def test_a_child_that_exits_on_sigterm_gives_its_status_and_a_deaf_one_loses_its_whole_group():
    polite = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    time.sleep(0.2)
    assert stop_process(polite, timeout_s=5) == -signal.SIGTERM

    deaf = subprocess.Popen([sys.executable, "-c", STUBBORN], start_new_session=True, stdout=subprocess.PIPE)
    grandchild = int(deaf.stdout.readline())
    assert _running(grandchild)
    t0 = time.monotonic()
    assert stop_process(deaf, timeout_s=0.5) == -signal.SIGKILL
    assert time.monotonic() - t0 < 5
    deadline = time.monotonic() + 5
    while _running(grandchild) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _running(grandchild)  # the whole group went, not only the child
    assert stop_process(deaf) == -signal.SIGKILL  # already stopped: its status again, nothing sent
    deaf.stdout.close()


COUNTS_TERMS = """
import signal, time
n = 0
def on_term(*_):
    global n
    n += 1
signal.signal(signal.SIGTERM, on_term)
print("ready", flush=True)
t0 = time.monotonic()
while not n and time.monotonic() - t0 < 30:
    time.sleep(0.01)
print("got it", flush=True)
time.sleep(1.0)  # as a run writing its checkpoint
print(n, flush=True)
"""


def test_a_child_already_sent_its_sigterm_is_waited_for_not_signalled_again():
    # a train takes a second SIGTERM as "stop now, without a checkpoint": a sweep stopping its runs sends one
    p = subprocess.Popen([sys.executable, "-c", COUNTS_TERMS], start_new_session=True, stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        p.send_signal(signal.SIGTERM)
        assert p.stdout.readline().strip() == "got it"
        assert stop_process(p, timeout_s=10, terminate=False) == 0
        assert p.stdout.readline().strip() == "1"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(5)
        p.stdout.close()
