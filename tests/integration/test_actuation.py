"""Router, sim and actuation as real processes on loopback: commands tilt the emulated rig, safety holds.

The sim serves its six emulated servos on a pty (linked into tmp_path), the
actuation service drives them through dynamixel-sdk, and the test watches the
sim's ground truth (SimTruth) over zenoh.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest

from shared import schemas
from shared.config import load_config
from tests.procs import REPO

CFG = load_config("center")
TILT_MAX = CFG.actuation.tilt_max_rad


class Watch:
    """Records every message of some topics with its arrival time (monotonic)."""

    def __init__(self, session, names, rig="sim"):
        from shared.bus import Subscriber

        self.log: dict[str, list] = {n: [] for n in names}
        self.full: dict[str, object] = {}  # the newest message with its bulk data (frames)
        self._lock = threading.Lock()
        self.subs = {n: Subscriber(session, n, rig, on_msg=lambda m, n=n: self._add(n, m)) for n in names}

    def _add(self, name, msg):
        t = time.monotonic()
        if isinstance(getattr(msg, "data", None), bytes):  # keep megabyte frames out of the log
            self.full[name] = msg
            msg = msgspec.structs.replace(msg, data=b"")
        with self._lock:
            self.log[name].append((t, msg))

    def items(self, name, since=0.0):
        with self._lock:
            return [(t, m) for t, m in self.log[name] if t >= since]

    def latest(self, name):
        with self._lock:
            return self.log[name][-1][1] if self.log[name] else None

    def wait(self, name, cond=lambda m: True, timeout_s=10.0, since=0.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for t, m in self.items(name, since):
                if cond(m):
                    return t, m
            time.sleep(0.01)
        return None


@pytest.fixture
def rig(router, procs, tmp_path):
    """router + sim serve (no camera) + actuation on the sim's servo link; yields handles and a bus watch."""
    from shared.bus import Publisher, open_session

    link = tmp_path / "ttyDXL"
    sim = procs.start(
        # the nominal plant: these tests measure actuation's limits, not one seed's randomised struts
        "sim", "serve", "--no-camera", "--servo-link", str(link), "--connect", router, "--set", 'sim.plant="nominal"',
        name="sim",
    )
    sim.wait_for_path(link, 30)
    act = procs.start("actuation", "--port", str(link), "--connect", router, "-v", name="actuation")
    session = open_session(connect=[router])
    try:
        watch = Watch(session, ["truth", "telemetry", "alert", "command"])
        pubs = {n: Publisher(session, n, "sim") for n in ("command", "fault")}
        up = watch.wait("telemetry", lambda m: m.torque_on, timeout_s=30)
        assert up is not None, act.output()
        yield {"sim": sim, "act": act, "watch": watch, "pubs": pubs, "link": link, "router": router}
    finally:
        for s in watch.subs.values():
            s.close()
        session.close()


def _publish(pub, action, seconds, rate_hz=20.0):
    end = time.monotonic() + seconds
    t = 0.0
    while time.monotonic() < end:
        t = time.monotonic()
        pub.put(schemas.Command(action=action, source="test"))
        time.sleep(1.0 / rate_hz)
    return t


def _rp(truth):
    return truth.plate_rpy_rad[0], truth.plate_rpy_rad[1]


def test_scripted_teleop_tilts_the_plate_and_it_returns_to_level_when_commands_stop(rig):
    w = rig["watch"]
    script = "0.8 0 1.2\n0 -0.8 1.2\n"
    t0 = time.monotonic()
    tele = subprocess.run(
        [sys.executable, "-m", "services.cli", "teleop", "--connect", rig["router"], "--rate", "20"],
        input=script,
        text=True,
        capture_output=True,
        cwd=REPO,
        timeout=30,
    )
    assert tele.returncode == 0, tele.stderr
    cmds = w.items("command", since=t0)
    assert len(cmds) >= 30 and all(m.source == "teleop" for _, m in cmds)
    t_last = cmds[-1][0]
    # each phase: the last truth before the next phase began
    by_action = {}
    for tc, c in cmds:
        by_action.setdefault(c.action, []).append(tc)
    t_roll_end = max(by_action[(0.8, 0.0)])
    t_pitch_end = max(by_action[(0.0, -0.8)])
    roll_truth = [m for t, m in w.items("truth", t0) if t <= t_roll_end]
    pitch_truth = [m for t, m in w.items("truth", t0) if t_roll_end < t <= t_pitch_end]
    assert roll_truth and pitch_truth
    expected = 0.8 * TILT_MAX
    roll, pitch = _rp(roll_truth[-1])
    assert 0.5 * expected < roll < 1.5 * expected and abs(pitch) < 0.3 * expected, (roll, pitch)
    roll, pitch = _rp(pitch_truth[-1])
    assert -1.5 * expected < pitch < -0.5 * expected and abs(roll) < 0.3 * expected, (roll, pitch)
    # commands stopped at t_last: the plate comes back level, up to its own offset (~3 mrad) and what the
    # struts' hysteresis and creep hold back (a loop about 0.8° wide: docs/sim-model.md)
    level = w.wait("truth", lambda m: max(map(abs, _rp(m))) < 0.02, timeout_s=3.0, since=t_last)
    assert level is not None
    assert level[0] - t_last < 0.5, f"level after {level[0] - t_last:.3f} s"
    time.sleep(0.3)
    late = [m for t, m in w.items("truth", level[0] + 0.15)]
    assert late and all(max(map(abs, _rp(m))) < 0.02 for m in late)
    tel = w.latest("telemetry")
    assert tel.holding_level and tel.torque_on
    assert any(a.source == "actuation" and "holding level" in a.message for _, a in w.items("alert", t0))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_actuation_turns_all_six_servos_off(rig, sig, monkeypatch):
    from shared.bus import alive_services, open_session

    w = rig["watch"]
    assert w.wait("truth", lambda m: all(m.torque_on), timeout_s=3.0, since=time.monotonic()) is not None
    with open_session(connect=[rig["router"]]) as s:
        assert {"sim", "actuation"} <= alive_services(s, "sim")
    _publish(rig["pubs"]["command"], (0.5, 0.5), 0.5)
    t = time.monotonic()
    rig["act"].signal(sig)
    assert rig["act"].wait(10) == 0, rig["act"].output()
    off = w.wait("truth", lambda m: m.torque_on == (False,) * 6, timeout_s=3.0, since=t)
    assert off is not None, rig["act"].output()
    assert "Traceback" not in rig["act"].output()
    # and the emulated servos say so themselves, over the same port, with the real SDK
    from dynamixel_sdk import PacketHandler, PortHandler, port_handler

    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)  # slack for a loaded host

    port = PortHandler(str(rig["link"]))
    assert port.openPort()
    try:
        ph = PacketHandler(2.0)
        for i in range(1, 7):
            assert ph.read1ByteTxRx(port, i, 64)[:2] == (0, 0)
    finally:
        port.closePort()


def test_injected_servo_error_ends_with_all_torque_off_and_an_alert(rig):
    w = rig["watch"]
    _publish(rig["pubs"]["command"], (0.3, 0.0), 0.4)
    t = time.monotonic()
    rig["pubs"]["fault"].put(schemas.Fault(kind="servo_error", servo_ids=(3,), error_bits=0x20))
    alert = w.wait("alert", lambda a: a.level == "error" and "servo 3" in a.message, timeout_s=5.0, since=t)
    assert alert is not None, rig["act"].output()
    assert "overload" in alert[1].message and "torque off" in alert[1].message
    assert w.wait("truth", lambda m: m.torque_on == (False,) * 6, timeout_s=3.0, since=t) is not None
    # commands no longer move anything while faulted
    _publish(rig["pubs"]["command"], (0.8, 0.0), 0.5)
    tel = w.wait("telemetry", lambda m: not m.torque_on and m.hw_error[2] == 0x20, timeout_s=3.0, since=t)
    assert tel is not None
    assert rig["act"].alive() and rig["sim"].alive()


def test_garbage_and_out_of_range_commands_are_survived_and_clamped(rig):
    w = rig["watch"]
    raw_cmd, raw_fault = rig["pubs"]["command"]._pub, rig["pubs"]["fault"]._pub
    for junk in (b"", b"\xff" * 50, b"not msgpack", schemas.Fault().__class__.__name__.encode()):
        raw_cmd.put(junk)
        raw_fault.put(junk)
    rig["pubs"]["command"].put(schemas.Command(action=(float("nan"), float("inf")), source="test"))
    t = time.monotonic()
    _publish(rig["pubs"]["command"], (5.0, -9.0), 1.2)
    tilted = [m for tt, m in w.items("truth", t + 0.6)]
    assert tilted
    roll, pitch = _rp(tilted[-1])
    # the command saturates at the tilt limit, which bounds the combined tilt (a diagonal is no steeper
    # than an axis): roll > 0, pitch < 0, their combined tilt near the limit, not beyond it (plus the sim's slack)
    assert roll > 0 > pitch and 0.5 * TILT_MAX < math.hypot(roll, pitch) < 1.3 * TILT_MAX, (roll, pitch)
    assert all(math.isfinite(v) for m in tilted for v in m.plate_rpy_rad)
    assert rig["act"].alive() and rig["sim"].alive()
    assert w.latest("telemetry").torque_on
    said = [a for _, a in w.items("alert") if a.source == "actuation" and "undecodable" in a.message]
    assert said, "actuation did not report the dropped payloads"
    # a buckle fault through the bus: +240° (2731 ticks) on the neutrals of servos 1, 3, 5; clear undoes it
    before = w.latest("telemetry").goal_ticks
    t = time.monotonic()
    rig["pubs"]["fault"].put(schemas.Fault(kind="buckle"))
    _publish(rig["pubs"]["command"], (5.0, -9.0), 0.5)
    tel = w.wait("telemetry", lambda m: abs(m.goal_ticks[0] - before[0]) > 2000, timeout_s=3, since=t)
    assert tel is not None
    moved = [
        i + 1 for i, (a, b) in enumerate(zip(tel[1].goal_ticks, before, strict=True)) if abs(a - b) > 2000
    ]
    assert moved == [1, 3, 5]
    t = time.monotonic()
    rig["pubs"]["fault"].put(schemas.Fault(kind="clear"))
    _publish(rig["pubs"]["command"], (5.0, -9.0), 0.5)
    assert w.wait("telemetry", lambda m: m.goal_ticks == before, timeout_s=3, since=t) is not None


def test_missing_serial_port_is_a_one_line_error(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "actuation", "--port", str(tmp_path / "ttyNONE")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=30,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "does not exist" in lines[0] and "Traceback" not in out.stderr
    assert not Path(tmp_path / "ttyNONE").exists()
    out = subprocess.run(
        [sys.executable, "-m", "services.cli", "actuation"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=30,
    )
    assert out.returncode == 2 and "no serial port given" in out.stderr and "Traceback" not in out.stderr


def test_an_exception_in_the_loop_still_turns_every_servo_off(router):
    """serve() with a bus whose goal write blows up mid-run: the error propagates, torque goes off first."""
    from services.actuation.dry_bus import FakeServoBus
    from services.actuation.service import serve

    class Exploding(FakeServoBus):
        def write_goals(self, ticks):
            if len(self.writes) >= 3:
                raise RuntimeError("bug in the loop")
            super().write_goals(ticks)

    bus = Exploding()
    bus.fail_torque_ids = set()
    stop = threading.Event()
    done = {}

    def target():
        try:
            serve(CFG, "fake", [router], "exploding", stop, bus_factory=lambda: bus)
        except RuntimeError as e:
            done["error"] = str(e)

    th = threading.Thread(target=target)
    th.start()
    from shared.bus import Publisher, open_session

    with open_session(connect=[router]) as s:
        pub = Publisher(s, "command", "exploding")
        for _ in range(100):
            if "error" in done:
                break
            pub.put(schemas.Command(action=(0.3, 0.1), source="test"))
            time.sleep(0.05)
    stop.set()
    th.join(10)
    assert not th.is_alive()
    assert done.get("error") == "bug in the loop"
    assert bus.torque == [False] * 6 and bus.closed


def test_losing_the_servo_bus_ends_actuation_with_an_error_not_a_traceback(rig):
    w = rig["watch"]
    t = time.monotonic()
    rig["sim"].stop()  # the pty goes away under the running service
    rc = rig["act"].wait(15)
    out = rig["act"].output()
    assert rc == 1, out
    assert "servo bus lost" in out and "Traceback" not in out
    assert (
        w.wait("alert", lambda a: a.source == "actuation" and "bus lost" in a.message, 2.0, since=t)
        is not None
    )


def test_with_sim_clock_the_command_watchdog_counts_sim_seconds(router, procs, tmp_path):
    """A sim at a quarter of real time: 0.2 s of sim time without commands is 0.8 s of wall time."""
    from shared.bus import Publisher, open_session

    link = tmp_path / "ttyDXL"
    sim = procs.start(
        "sim",
        "serve",
        "--no-camera",
        "--real-time-factor",
        "0.25",
        "--servo-link",
        str(link),
        "--connect",
        router,
    )
    sim.wait_for_path(link, 30)
    act = procs.start("actuation", "--port", str(link), "--connect", router, "--sim-clock", name="actuation")
    with open_session(connect=[router]) as session:
        w = Watch(session, ["telemetry", "alert"])
        pub = Publisher(session, "command", "sim")
        assert w.wait("telemetry", lambda m: m.torque_on, timeout_s=30) is not None, act.output()
        t_last = _publish(pub, (0.3, 0.0), 1.5, rate_hz=20)
        held = w.wait("alert", lambda a: "holding level" in a.message, timeout_s=5, since=t_last)
        assert held is not None, act.output()
        waited = held[0] - t_last
        assert 0.5 < waited < 2.5, waited  # ~0.8 s: the wall-clock watchdog would have fired at 0.2 s
        for s in w.subs.values():
            s.close()


def test_sigkill_of_actuation_leaves_every_servo_stopped_by_its_bus_watchdog(rig, procs, monkeypatch):
    """Used to: the servos stayed powered, driving to their last goal, until a restart 1.4 s later."""
    _publish(rig["pubs"]["command"], (0.5, -0.5), 0.5)
    rig["act"].signal(signal.SIGKILL)
    rig["act"].wait(10)
    time.sleep(0.3)  # the watchdog is 100 ms; the emulator polls every 20 ms
    from dynamixel_sdk import PacketHandler, PortHandler, port_handler

    monkeypatch.setattr(port_handler, "LATENCY_TIMER", 50)  # slack for a loaded host
    port = PortHandler(str(rig["link"]))
    assert port.openPort()
    try:
        ph = PacketHandler(2.0)
        fired = [ph.read1ByteTxRx(port, i, 98)[0] for i in range(1, 7)]
        assert fired == [0xFF] * 6, fired  # each servo's register reads -1: it stopped
        # and it refuses goals until someone clears it
        _, err = ph.write4ByteTxRx(port, 1, 116, 2048)
        assert err & 0x7F == 0x04  # data range error
    finally:
        port.closePort()
    # a new actuation clears the fired watchdogs, powers the servos and holds level again
    t = time.monotonic()
    rig["act"] = procs.start("actuation", "--port", str(rig["link"]), "--connect", rig["router"], name="actuation2")
    up = rig["watch"].wait("telemetry", lambda m: m.torque_on, timeout_s=30, since=t)
    assert up is not None, rig["act"].output()


def test_during_a_keyed_run_actuation_drives_with_the_learners_sealed_commands_and_refuses_a_copy(rig, procs, tmp_path):
    """Actuation fetches the run key from the supervisor (its own Diffie-Hellman) and then tracks the learner;
    a Command that copies the learner's identity, run id and state with a fresh seq but no MAC drives nothing."""
    from shared.bus import open_session, request
    from shared.topics import query_key, topic
    from tests.fake_rig import FakeRigProc

    router, watch = rig["router"], rig["watch"]
    procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor")
    procs.start("learner", "--connect", router, "--set", f'supervisor.runs_dir="{tmp_path}"', name="learner")
    procs.items.append(FakeRigProc("--connect", router, name="fake_rig"))  # the States the learner acts on
    with open_session(connect=[router]) as s:
        deadline = time.monotonic() + 60
        rep: dict = {}
        while time.monotonic() < deadline:
            try:
                rep = request(s, query_key("sim"), {"op": "start", "algo": "pd", "run_id": "k"}, timeout_s=2.0)
                break
            except Exception:
                time.sleep(0.3)
        assert rep.get("ok"), rep
        cmd = watch.wait("command", lambda m: m.run_id == "k" and m.mac, timeout_s=60)
        assert cmd is not None, procs.dump()
        t_cmd = cmd[0]
        # actuation tracks the sealed commands: it got the key
        tracking = watch.wait("telemetry", lambda m: not m.holding_level, timeout_s=20, since=t_cmd)
        assert tracking is not None, procs.dump()
        key = topic("command").key("sim")
        refused = None
        for _ in range(3):  # actuation alerts on refusals at most once a second, naming the latest: so after a quiet second
            t0 = time.monotonic()
            time.sleep(1.1)
            if any("refused" in m.message for _, m in watch.items("alert", since=t0)):
                continue  # some other refusal spoke meanwhile: another quiet second
            t0 = time.monotonic()
            for _ in range(10):
                real = [m for _, m in watch.items("command") if m.mac][-1]  # the learner's newest, not a copy
                s.put(key, msgspec.msgpack.encode(schemas.Command(
                    seq=real.seq + 1, action=(1.0, 1.0), source="learner", state_seq=real.state_seq,
                    state_capture_ns=real.state_capture_ns, run_id=real.run_id, sender=real.sender)))
                time.sleep(0.02)
            refused = watch.wait("alert", lambda m: m.source == "actuation" and "refused" in m.message,
                                 timeout_s=2, since=t0)
            if refused is not None and "key MAC" in refused[1].message:
                break
        assert refused is not None and "key MAC" in refused[1].message, \
            [m.message for _, m in watch.items("alert", since=t0)]
        # and the learner's own commands go on driving
        assert watch.wait("telemetry", lambda m: not m.holding_level, timeout_s=5, since=time.monotonic())
        request(s, query_key("sim"), {"op": "stop"}, timeout_s=3.0)
