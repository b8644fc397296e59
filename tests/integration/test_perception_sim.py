"""`sim serve` renders, `perception` estimates: the State matches the sim's own truth."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.procs import REPO


def _has_sim_serve() -> bool:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "sim", "serve", "--help"],
        cwd=REPO,
        capture_output=True,
        timeout=60,
    )
    return out.returncode == 0


def test_perception_follows_the_simulated_rig(router, procs):
    from shared.bus import Subscriber, open_session

    if not _has_sim_serve():
        pytest.skip("`sim serve` is not registered in this checkout")

    sim = procs.start("sim", "serve", "--connect", router, "--start", "0.08", "-0.05", name="sim")
    perc = procs.start("perception", "--connect", router, "--report-s", "2", name="perception")
    truths: list = []
    lock = threading.Lock()

    def keep_truth(m):
        with lock:
            truths.append(m)

    with open_session(connect=[router]) as session:
        Subscriber(session, "truth", "sim", on_msg=keep_truth)
        states = Subscriber(session, "state", "sim")
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and states.received < 60:
            assert sim.alive(), sim.output()
            assert perc.alive(), perc.output()
            time.sleep(0.1)
        assert states.received >= 60, f"{sim.output()}\n{perc.output()}"
        n0, t0 = states.received, time.monotonic()
        got = []
        while time.monotonic() - t0 < 3.0:
            m = states.wait_next(1.0)
            if m is not None:
                got.append(m)
        rate = (states.received - n0) / (time.monotonic() - t0)
    with lock:
        stamps = np.array([t.sim_time_ns for t in truths])
        tr = list(truths)
    # the frame was rendered from the truth at its capture stamp; compare with the nearest truth sample
    tilt_err, puck_err = [], []
    for m in got:
        assert m.plate_valid and m.puck_valid, m
        t = tr[int(np.argmin(np.abs(stamps - m.capture_stamp_ns)))]
        tilt_err.append(np.degrees(np.abs(np.array(m.plate_rpy_rad) - t.plate_rpy_rad)))
        puck_err.append(np.hypot(*(np.array(m.puck_xy_m) - t.puck_xy_m)))
    assert np.mean(tilt_err) < 0.5 and np.mean(puck_err) < 0.003, (np.mean(tilt_err, 0), np.mean(puck_err))
    # sim (1 kHz physics + rendering) and perception share this machine's cores with the test, so only
    # "it streams" is asserted here; the 60 Hz rate is test_perception_service's job
    assert rate >= 20, f"{rate:.1f} states/s\n{perc.output()}"
