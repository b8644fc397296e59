"""`softstewart sim serve` as a real process: frames, truth and clock on the bus, servos on a pty, clean exit."""

from __future__ import annotations

import random
import signal
import time

import pytest

from shared import schemas
from shared.config import load_config
from tests.integration.test_actuation import Watch

CFG = load_config("center")


def _start_sim(procs, router, link, *extra):
    sim = procs.start("sim", "serve", "--servo-link", str(link), "--connect", router, *extra, name="sim")
    sim.wait_for_path(link, 30)
    return sim


@pytest.fixture
def session(router):
    from shared.bus import open_session

    s = open_session(connect=[router])
    try:
        yield s
    finally:
        s.close()


def test_serves_frames_truth_clock_and_six_servos_in_real_time(router, procs, tmp_path, session, monkeypatch):
    from dynamixel_sdk import PacketHandler, PortHandler, port_handler

    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)  # slack for a loaded host

    link = tmp_path / "servos"
    w = Watch(session, ["frame", "truth", "clock"])
    sim = _start_sim(procs, router, link, "--start", "0.05", "-0.03")
    assert w.wait("frame", timeout_s=20) is not None, sim.output()
    t0 = time.monotonic()
    time.sleep(2.0)
    t1 = time.monotonic()
    frames = w.items("frame", t0)
    clocks = w.items("clock", t0)
    truths = w.items("truth", t0)
    # rates of sim time, delivered in real time (loose bounds: two shared cores)
    assert len(frames) >= 0.5 * CFG.camera.fps * (t1 - t0), len(frames)
    assert len(truths) >= 50 * (t1 - t0) and len(clocks) >= 100 * (t1 - t0)
    f = w.full["frame"]
    assert (f.width, f.height, f.encoding) == (CFG.camera.width, CFG.camera.height, "mono8")
    assert len(f.data) == f.width * f.height and f.capture_stamp_ns > 0
    sim_dt = (clocks[-1][1].sim_time_ns - clocks[0][1].sim_time_ns) / 1e9
    wall_dt = clocks[-1][0] - clocks[0][0]
    assert 0.8 < sim_dt / wall_dt < 1.2, (sim_dt, wall_dt)
    # sim time is wall-like: a service on the wall clock agrees with it to within a fraction of a second
    assert abs(clocks[-1][1].sim_time_ns - time.time_ns()) < 0.5e9
    truth = truths[-1][1]
    assert abs(truth.puck_xy_m[0] - 0.05) < 0.03 and abs(truth.puck_xy_m[1] + 0.03) < 0.03
    assert truth.torque_on == (False,) * 6  # servos power up with torque off
    # the link is a Dynamixel bus that the real SDK talks to from another process
    port = PortHandler(str(link))
    assert port.openPort()
    try:
        ph = PacketHandler(2.0)
        port.writePort(bytes(random.Random(1).randrange(256) for _ in range(5000)))  # line noise
        time.sleep(0.2)
        assert [ph.ping(port, i)[:2] for i in range(1, 7)] == [(1020, 0)] * 6
        assert ph.write1ByteTxRx(port, 1, 64, 1) == (0, 0)
        assert w.wait("truth", lambda m: m.torque_on[0], timeout_s=2.0, since=time.monotonic()) is not None
    finally:
        port.closePort()
    sim.signal(signal.SIGTERM)
    assert sim.wait(10) == 0, sim.output()
    assert not link.exists()  # the link goes with the sim
    assert "Traceback" not in sim.output()
    for s in w.subs.values():
        s.close()


def test_faults_releases_and_garbage_from_the_bus(router, procs, tmp_path, session):
    from shared.bus import Publisher

    link = tmp_path / "servos"
    w = Watch(session, ["truth", "alert"])
    sim = _start_sim(procs, router, link, "--no-camera")
    pub_fault = Publisher(session, "fault", "sim")
    pub_release = Publisher(session, "release", "sim")
    assert w.wait("truth", timeout_s=20) is not None
    time.sleep(0.3)
    for junk in (b"", b"\x00\x01garbage", b"\x93\xa8fault.v1"):
        pub_fault._pub.put(junk)
        pub_release._pub.put(junk)
    junk_alert = w.wait("alert", lambda a: a.source == "sim" and "undecodable" in a.message, timeout_s=5)
    assert junk_alert is not None, sim.output()
    t = time.monotonic()
    pub_fault.put(schemas.Fault(kind="servo_error", servo_ids=()))  # names no servo: refused, not fatal
    alert = w.wait(
        "alert", lambda a: a.source == "sim" and "names no servo" in a.message, timeout_s=5, since=t
    )
    assert alert is not None, sim.output()
    pub_fault.put(schemas.Fault(kind="servo_error", servo_ids=(9,)))
    assert w.wait("alert", lambda a: "no servo with id 9" in a.message, timeout_s=5, since=t) is not None
    pub_fault.put(schemas.Fault(kind="cut"))
    pub_fault.put(schemas.Fault(kind="buckle"))
    t = time.monotonic()
    pub_release.put(schemas.Release(xy_m=(-0.08, 0.06)))
    placed = w.wait(
        "truth", lambda m: abs(m.puck_xy_m[0] + 0.08) < 0.01 and abs(m.puck_xy_m[1] - 0.06) < 0.01, 5, t
    )
    assert placed is not None, sim.output()
    assert sim.alive()
    sim.signal(signal.SIGINT)
    assert sim.wait(10) == 0, sim.output()
    assert not link.exists()
    for s in w.subs.values():
        s.close()


def test_real_time_factor_zero_runs_faster_than_the_wall_clock(router, procs, tmp_path, session):
    w = Watch(session, ["clock"])
    sim = _start_sim(procs, router, tmp_path / "servos", "--no-camera", "--real-time-factor", "0")
    assert w.wait("clock", timeout_s=20) is not None, sim.output()
    t0 = time.monotonic()
    time.sleep(1.5)
    clocks = w.items("clock", t0)
    sim_dt = (clocks[-1][1].sim_time_ns - clocks[0][1].sim_time_ns) / 1e9
    wall_dt = clocks[-1][0] - clocks[0][0]
    assert sim_dt > 2.0 * wall_dt, (sim_dt, wall_dt)
    for s in w.subs.values():
        s.close()


def test_a_link_path_that_is_a_real_file_is_a_clear_error(router, tmp_path):
    import subprocess
    import sys

    from tests.procs import REPO

    f = tmp_path / "taken"
    f.write_text("not a link")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli",
            "sim",
            "serve",
            "--no-camera",
            "--servo-link",
            str(f),
            "--connect",
            router,
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert (
        out.returncode == 2 and "exists and is not a symlink" in out.stderr and "Traceback" not in out.stderr
    )
    assert f.read_text() == "not a link"
