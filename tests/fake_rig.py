"""A stand-in for sim + perception + actuation, for tests of the learner and supervisor alone.

    python -m tests.fake_rig --connect tcp/HOST:PORT [--seconds S]

Publishes States at 60 Hz of a puck that the latest Command accelerates
(a ≈ k·g·sin(tilt), as on the plate) and declares liveliness for "sim",
"perception" and "actuation", so a supervisor watching those runs its run.
``--clock-rtf R`` also publishes a sim Clock running R times real time (and
States at 60 Hz of that sim time).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

from shared import schemas as s
from shared.bus import Publisher, Subscriber, declare_alive, open_session
from tests.procs import REPO, Proc


class FakeRigProc(Proc):
    """This module as a test process (``python -m tests.fake_rig ARGS``), with Proc's stop() and logs."""

    def __init__(self, *args: str, name: str = "fake_rig"):
        self.args = [sys.executable, "-m", "tests.fake_rig", *args]
        self.name = name
        self.log = tempfile.NamedTemporaryFile(prefix=f"softstewart-{name}-", suffix=".log", delete=False)
        self.p = subprocess.Popen(self.args, cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
                                  stdin=subprocess.DEVNULL, start_new_session=True,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--seconds", type=float, default=0.0)
    ap.add_argument("--rig", default="sim")
    ap.add_argument("--clock-rtf", type=float, default=0.0, help="publish a sim Clock this many times real time")
    a = ap.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with open_session(connect=[a.connect]) as sess:
        tokens = [declare_alive(sess, a.rig, n) for n in ("sim", "perception", "actuation")]
        clock_pub = Publisher(sess, "clock", a.rig) if a.clock_rtf > 0 else None
        t_wall0 = time.time_ns()

        def sim_now() -> int:
            return t_wall0 + int(a.clock_rtf * (time.time_ns() - t_wall0))

        pub = Publisher(sess, "state", a.rig, clock=sim_now if clock_pub else time.time_ns)
        cmd = Subscriber(sess, "command", a.rig)
        x, y, vx, vy = 0.05, -0.03, 0.0, 0.0
        dt = 1 / 60
        t0 = time.monotonic()
        while not stop.is_set() and (a.seconds <= 0 or time.monotonic() - t0 < a.seconds):
            c = cmd.latest(max_age_s=0.2)
            # as actuation's chain does: a non-finite action is level, the rest clipped to [-1, 1]
            a0, a1 = ((v if math.isfinite(v) else 0.0) for v in (c.action if c else (0.0, 0.0)))
            roll, pitch = 0.14 * max(-1.0, min(1.0, a0)), 0.14 * max(-1.0, min(1.0, a1))
            vx = 0.99 * vx + 0.8 * 9.81 * math.sin(pitch) * dt
            vy = 0.99 * vy - 0.8 * 9.81 * math.sin(roll) * dt
            x = max(-0.18, min(0.18, x + vx * dt))
            y = max(-0.18, min(0.18, y + vy * dt))
            pub.put(s.State(capture_stamp_ns=time.time_ns(), puck_xy_m=(x, y), puck_vel_mps=(vx, vy),
                            plate_rpy_rad=(roll, pitch, 0.0), puck_valid=True, plate_valid=True))
            if clock_pub is not None:
                clock_pub.put(s.Clock(sim_time_ns=sim_now()))
            stop.wait(dt / max(a.clock_rtf, 1.0))
        for t in tokens:
            t.undeclare()
        cmd.close()


if __name__ == "__main__":
    main()


def start_supervised_pd_stack(procs, router: str, runs_dir):
    """Supervisor, learner and a fake rig on ``router`` (every process stopped by ``procs``):
    returns (learner, rig), the two a test usually kills or replaces."""
    procs.start("supervisor", "--connect", router, "--runs-dir", str(runs_dir), name="supervisor")
    learner = procs.start("learner", "--connect", router, "--set", f'supervisor.runs_dir="{runs_dir}"',
                          name="learner")
    rig = FakeRigProc("--connect", router, name="fake_rig")
    procs.items.append(rig)
    return learner, rig


class SupervisorClient:
    """A test's requests to the supervisor of rig "sim" over ``session``; a wait that fails shows every log."""

    def __init__(self, session, procs):
        self.session, self.procs = session, procs

    def request(self, payload: dict, timeout_s: float = 5.0, retry_s: float = 0.0) -> dict:
        """The supervisor's reply; with ``retry_s``, asked again while no supervisor answers (one starting)."""
        from shared.bus import BusError, request
        from shared.topics import query_key

        deadline = time.monotonic() + retry_s
        while True:
            try:
                return request(self.session, query_key("sim"), payload, timeout_s=timeout_s)
            except BusError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)

    def status(self) -> dict:
        return self.request({"op": "status"}, timeout_s=3.0)

    def wait(self, pred, timeout_s: float, what: str) -> dict:
        """Poll the status until ``pred(status)``; a clear failure with every process's log otherwise."""
        deadline = time.monotonic() + timeout_s
        st: dict = {}
        while time.monotonic() < deadline:
            try:
                st = self.status()
            except Exception:
                st = {}
            if st and pred(st):
                return st
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}: {st}\n{self.procs.dump()}")
