"""Actuation safety: the pure decisions, and the service loop over a fake servo bus and a local zenoh session."""

from __future__ import annotations

import logging
import threading

import msgspec
import numpy as np
import pytest

from services.actuation.dry_bus import FakeServoBus
from services.actuation.safety import Mode, Safety, describe_hw_error, hw_error_summary, slew
from services.actuation.servo_bus import ServoBusError
from shared import schemas
from shared.config import load_config


@pytest.fixture(scope="module")
def cfg():
    return load_config("center")


def test_commands_must_be_fresh_or_the_plate_holds_level(cfg):
    s = Safety(cfg.actuation)
    assert s.decide(0.0, float("inf")) == s.decide(0.0, float("inf"))
    assert s.decide(0.0, float("inf")).mode is Mode.HOLD
    assert s.decide(1.0, 0.05).mode is Mode.TRACK
    assert s.decide(1.0, cfg.actuation.command_timeout_s + 0.01).mode is Mode.HOLD
    assert "no fresh command" in s.decide(1.0, 0.3).reason


def test_invalid_or_stale_state_holds_after_its_timeout_but_a_rig_without_perception_does_not(cfg):
    t_out = cfg.actuation.state_timeout_s
    s = Safety(cfg.actuation)
    s.observe_state(None, float("inf"), 0.0)  # no perception at all: commands still drive
    assert s.decide(0.0, 0.0).mode is Mode.TRACK
    s.observe_state(False, 0.0, 1.0)
    assert s.decide(1.0 + t_out / 2, 0.0).mode is Mode.TRACK  # a brief dropout is ridden through
    s.observe_state(False, 0.0, 1.0 + t_out)
    assert s.decide(1.0 + t_out, 0.0).mode is Mode.HOLD
    s.observe_state(True, 0.0, 2.0)
    assert s.decide(2.0, 0.0).mode is Mode.TRACK
    # perception stopped: the last (valid) state grows old
    s.observe_state(True, t_out + 0.05, 3.0)
    d = s.decide(3.0, 0.0)
    assert d.mode is Mode.HOLD and "state" in d.reason


def test_hardware_error_latches_a_fault_until_cleared(cfg):
    s = Safety(cfg.actuation)
    assert not s.observe_hw_error((1, 2, 3, 4, 5, 6), (0,) * 6)
    assert s.observe_hw_error((1, 2, 3, 4, 5, 6), (0, 0, 0x20, 0, 0, 0x04))
    assert not s.observe_hw_error((1, 2, 3, 4, 5, 6), (0, 0, 0x20, 0, 0, 0x04))  # only the first latches
    d = s.decide(0.0, 0.0)
    assert d.mode is Mode.FAULT and "servo 3: overload" in d.reason and "servo 6: overheating" in d.reason
    s.clear()
    assert s.decide(0.0, 0.0).mode is Mode.TRACK


def test_error_words_and_slew():
    assert describe_hw_error(0x24) == "overheating, overload"
    assert describe_hw_error(0x41).startswith("input voltage, unknown bits")
    assert hw_error_summary((1, 2), (0, 1)) == "servo 2: input voltage"
    out = slew(np.array([0.1, -0.2]), np.zeros(2), 0.05)
    assert np.allclose(out, [0.05, -0.15])
    assert np.allclose(slew(out, np.zeros(2), 1.0), 0.0)


def test_fake_bus_torque_off_tries_every_servo_even_when_one_fails():
    bus = FakeServoBus()
    assert bus.set_torque(True) == []
    bus.fail_torque_ids = {2}
    errors = bus.set_torque(False)
    assert len(errors) == 1 and "servo 2" in errors[0]
    assert bus.torque == [False, True, False, False, False, False]  # all others are off


# --- the service loop over a fake bus ---------------------------------------------------------------


class FakeClock:
    """The service's clock, moved by hand: arrival times and watchdogs follow it, not the wall."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def service(cfg):
    """An Actuation over FakeServoBus, a fake clock and a standalone zenoh peer session (no network)."""
    from services.actuation.service import Actuation
    from shared.bus import Publisher, Subscriber, open_session

    session = open_session(connect=(), mode="peer")
    bus = FakeServoBus()
    clock = FakeClock()
    act = Actuation(cfg, bus, session, "unit", clock=clock)
    act.fake_clock = clock
    act.test_session = session
    pubs = {n: Publisher(session, n, "unit") for n in ("command", "fault", "state", "schedule")}
    alerts = Subscriber(session, "alert", "unit")
    try:
        act.start()
        yield act, bus, pubs, alerts
    finally:
        act.shutdown()
        act.close()
        session.close()


def _wait_for(cond, timeout_s=2.0):
    ev = threading.Event()
    for _ in range(int(timeout_s / 0.01)):
        if cond():
            return True
        ev.wait(0.01)
    return False


def _send(act, pub, msg, sub):
    n = sub.received
    pub.put(msg)
    assert _wait_for(lambda: sub.received > n)


def test_service_tilts_on_commands_clamps_bad_ones_and_holds_when_they_stop(service, cfg):
    act, bus, pubs, _ = service
    clk = act.fake_clock
    level = act.chain.level_ticks().tolist()
    assert bus.torque == [True] * 6 and list(bus.writes[-1]) == level
    for _ in range(5):
        clk.t += 0.05
        _send(act, pubs["command"], schemas.Command(action=(5.0, -9.0), source="test"), act.sub_command)
        act.step(clk.t)
    tilted = np.array(bus.writes[-1])
    assert act.chain.clipped >= 1 and not np.array_equal(tilted, level)
    # clamped: the very goals the extreme legal command (1, -1) gives through the same chain and timing
    ref = act.chain.__class__(cfg.actuation, cfg.geometry)
    for dt in (cfg.actuation.command_timeout_s, 0.05, 0.05, 0.05, 0.05):
        expect = ref.command_to_ticks((1.0, -1.0), dt)
    assert np.array_equal(tilted, expect)
    clk.t += 0.05
    _send(act, pubs["command"], schemas.Command(action=(float("nan"), 0.0), source="test"), act.sub_command)
    act.step(clk.t)
    assert np.all(np.isfinite(bus.writes[-1]))
    # the same command seen again is not fresh: no new write
    n = len(bus.writes)
    act.step(clk.t + 0.01)
    assert len(bus.writes) == n
    # no fresh command within the timeout: hold, ramping back to level within the rate limit
    clk.t += cfg.actuation.command_timeout_s + 0.01
    d = act.step(clk.t)
    assert d.mode is Mode.HOLD and bus.writes[-1] != tuple(level)  # the first hold step is a ramp step
    steps = []
    for _ in range(100):
        clk.t += 0.01
        act.step(clk.t)
        steps.append(np.abs(np.array(bus.writes[-1]) - level).max())
    assert list(bus.writes[-1]) == level and len(bus.writes) > n + 3
    assert all(b <= a for a, b in zip(steps, steps[1:], strict=False))  # monotone, no jump past level
    assert act.counters["holds"] == 1


def test_service_holds_on_invalid_state_and_resumes_when_it_is_valid(service, cfg):
    act, bus, pubs, _ = service
    clk = act.fake_clock
    _send(act, pubs["state"], schemas.State(puck_valid=False, plate_valid=True), act.sub_state)
    t_end = clk.t + cfg.actuation.state_timeout_s + 0.2
    d = None
    while clk.t < t_end:
        clk.t += 0.05
        _send(act, pubs["command"], schemas.Command(action=(0.5, 0.0), source="test"), act.sub_command)
        d = act.step(clk.t)
    assert d.mode is Mode.HOLD and "state" in d.reason
    _send(act, pubs["state"], schemas.State(puck_valid=True, plate_valid=True), act.sub_state)
    clk.t += 0.05
    _send(act, pubs["command"], schemas.Command(action=(0.5, 0.0), source="test"), act.sub_command)
    assert act.step(clk.t).mode is Mode.TRACK


def test_service_hardware_error_turns_all_torque_off_and_alerts(service):
    act, bus, _, alerts = service
    bus.inject_error(4, 0x20)
    act._telemetry(act.fake_clock.t, act.step(act.fake_clock.t))
    assert bus.torque == [False] * 6 and act.safety.faulted
    assert _wait_for(lambda: alerts.latest() is not None and alerts.latest().level == "error")
    assert "servo 4: overload" in alerts.latest().message
    n = len(bus.writes)
    act.step(1.1)
    assert len(bus.writes) == n  # no goals while faulted
    # clear: reboot the servo in error, torque back on, level
    act._apply_fault(schemas.Fault(kind="clear"), 2.0)
    assert bus.reboots == [4] and bus.torque == [True] * 6 and not act.safety.faulted


def test_service_buckle_moves_three_neutrals_and_clear_restores(service, cfg):
    act, bus, pubs, _ = service
    level = np.array(act.chain.level_ticks())
    pubs["fault"].put(schemas.Fault(kind="buckle"))
    assert _wait_for(lambda: act.sub_fault.received >= 1)
    act.step(5.0)
    buckled = np.array(bus.writes[-1])
    moved = [s.id for s, d in zip(cfg.actuation.servos, buckled - level, strict=True) if abs(d) > 2000]
    assert moved == list(cfg.actuation.buckle_servo_ids)  # 240° = 2731 ticks
    pubs["fault"].put(schemas.Fault(kind="clear"))
    assert _wait_for(lambda: act.sub_fault.received >= 2)
    act.step(5.1)
    assert np.array_equal(bus.writes[-1], level)


def test_service_counts_drops_and_reports_garbage_on_its_topics(service):
    act, bus, pubs, alerts = service
    pubs["command"]._pub.put(b"\x00garbage")
    pubs["fault"]._pub.put(b"")
    pubs["command"]._pub.put(msgspec.msgpack.encode(schemas.Fault(kind="cut")))  # the wrong type
    assert _wait_for(lambda: act.sub_command.dropped == 2 and act.sub_fault.dropped == 1)
    act.step(act.fake_clock.t)  # still steps, and says so
    assert _wait_for(lambda: alerts.latest() is not None and "undecodable" in alerts.latest().message)
    assert "dropped 3" in alerts.latest().message
    _send(act, pubs["command"], schemas.Command(action=(0.2, 0.0), source="test"), act.sub_command)
    act.fake_clock.t += 0.05
    n = len(bus.writes)
    act.step(act.fake_clock.t)
    assert len(bus.writes) == n + 1  # and valid commands still drive the servos


def test_dynamixel_bus_missing_port_is_a_clear_error(tmp_path):
    from services.actuation.servo_bus import DynamixelServoBus

    with pytest.raises(ServoBusError, match="does not exist"):
        DynamixelServoBus(str(tmp_path / "nope"))
    with pytest.raises(ServoBusError, match="no serial port"):
        DynamixelServoBus("")


def test_service_start_reboots_a_servo_left_in_error_and_powers_all(cfg):
    from services.actuation.service import Actuation
    from shared.bus import open_session

    with open_session(connect=(), mode="peer") as session:
        bus = FakeServoBus()
        bus.inject_error(5, 0x04)
        act = Actuation(cfg, bus, session, "unit2")
        try:
            act.start()
            assert bus.reboots == [5] and bus.torque == [True] * 6 and bus.mode == [4] * 6
        finally:
            act.shutdown()
            act.close()
        assert bus.torque == [False] * 6


# --- nothing on the bus is trusted: the clock, the commands (issue 18) --------------------------------


class Wall:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def test_a_spoofed_clock_cannot_stop_or_jump_the_safety_clock():
    from shared.clock import RateClock

    wall = Wall()
    clk = RateClock(wall=wall)
    sim = 0
    for _ in range(40):  # a sim at a quarter of real time: the clock follows its rate
        wall.t += 0.05
        sim += int(0.0125e9)
        clk.on_tick(sim)
    t0 = clk()
    wall.t += 1.0
    clk.on_tick(sim + int(0.25e9))
    assert clk() - t0 == pytest.approx(0.25, rel=0.05)
    # `pub clock '{"sim_time_ns":1900000000000000000}' --rate 2000`: no jump, and time goes on
    t1 = clk()
    for _ in range(200):
        wall.t += 0.0005
        clk.on_tick(1_900_000_000_000_000_000)
        clk.on_tick(sim)  # the real sim still ticking in between
    assert clk() - t1 == pytest.approx(0.1, rel=0.05)  # wall rate while distrusted: 0.1 s in 0.1 s
    assert clk.rejected_ticks > 0
    # a sim that stops ticking: the clock runs at the wall's rate, it never freezes
    t2 = clk()
    wall.t += 5.0
    assert clk() - t2 == pytest.approx(5.0, rel=0.05)
    # and however fast a believable sim claims to be, at most rate_max
    clk2 = RateClock(wall=wall)
    s2 = 0
    for _ in range(50):
        wall.t += 0.02
        s2 += int(0.02 * 9.0e9)
        clk2.on_tick(s2)
    assert 1.0 < clk2.rate <= clk2.rate_max


class _Sched:
    def __init__(self, run_id="run-a", phase="train", learner="L1"):
        self.run_id, self.phase, self.learner = run_id, phase, learner


def _cmd(seq, state_seq=7, capture=77, **kw):
    return schemas.Command(seq=seq, action=(0.5, 0.5), source=kw.pop("source", "learner"), state_seq=state_seq,
                           state_capture_ns=capture, run_id=kw.pop("run_id", "run-a"),
                           sender=kw.pop("sender", "L1"))


def test_the_gate_admits_only_the_current_runs_learner_with_fresh_state_at_the_task_rate(cfg):
    from services.actuation.safety import CommandGate

    g = CommandGate(cfg.actuation, control_hz=10.0)
    g.set_key("run-a", "L1", None)  # a supervisor that offers no run key: the checks below are all there is
    g.observe_state(7, 77, 0.0)
    assert "no run" in g.admit(_cmd(1), 0.05)  # no schedule: a learner command drives nothing
    assert g.admit(schemas.Command(action=(0.1, 0.0), source="teleop"), 0.05) == ""  # operator tool, no run
    g.observe_schedule(_Sched(), 0.0)
    assert g.admit(_cmd(1), 0.05) == ""
    assert "run" in g.admit(_cmd(2, run_id="other"), 0.2)
    assert "not run run-a's learner" in g.admit(_cmd(2, sender="outsider"), 0.2)
    assert "only its learner drives" in g.admit(schemas.Command(action=(0.1, 0.0), source="teleop"), 0.2)
    assert "duplicate" in g.admit(_cmd(1), 0.2)
    assert "never saw" in g.admit(_cmd(3, state_seq=8), 0.2)
    assert "never saw" in g.admit(_cmd(3, capture=78), 0.2)  # a forged capture stamp
    # a command whose state was captured an hour ago (here: arrived 0.5 s ago) is refused
    assert "old" in g.admit(_cmd(3), 0.5)
    # the task's rate: 10 Hz with a host's jitter (two in a row) passes; a third at once does not
    g.observe_state(8, 88, 0.55)
    assert all(g.admit(_cmd(k, state_seq=8, capture=88), 0.6 + k / 1000) == "" for k in (4, 5, 6))
    assert "faster" in g.admit(_cmd(7, state_seq=8, capture=88), 0.607)
    # an outsider with a copied identity at 100 Hz gets at most twice the task's rate, not 100 Hz
    ok = 0
    for k in range(100):
        t = 0.7 + k / 100
        g.observe_state(9 + k, 99, t)
        ok += g.admit(_cmd(100 + k, state_seq=9 + k, capture=99), t) == ""
    assert ok <= 2 * 10 * 1.0 + 3
    # the run stops (or the supervisor goes quiet): learner commands stop counting
    g.observe_schedule(_Sched(phase="paused"), 2.0)
    g.observe_state(1000, 100, 2.0)
    assert "no run" in g.admit(_cmd(500, state_seq=1000, capture=100), 2.05)


def test_one_forged_huge_seq_with_a_copied_identity_does_not_lock_the_learner_out(cfg):
    from services.actuation.safety import CommandGate

    g = CommandGate(cfg.actuation, control_hz=10.0)
    g.set_key("run-a", "L1", None)
    g.observe_schedule(_Sched(), 0.0)
    g.observe_state(7, 77, 0.0)
    assert g.admit(_cmd(1), 0.05) == ""
    g.observe_state(8, 88, 0.1)
    assert "more than its sender can have sent" in g.admit(_cmd(2**62, state_seq=8, capture=88), 0.15)
    g.observe_state(9, 99, 0.2)
    assert g.admit(_cmd(2, state_seq=9, capture=99), 0.25) == ""  # the real learner's next command still drives


def test_with_a_run_key_the_gate_holds_until_it_has_it_then_admits_only_sealed_commands(cfg):
    from services.actuation.safety import KEY_RETRY_S, CommandGate
    from shared import runkey

    key = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "run-a", "L1")
    g = CommandGate(cfg.actuation, control_hz=10.0)
    assert g.key_wanted(0.0) is None  # no run: no key to ask for
    g.observe_schedule(_Sched(), 0.0)
    assert g.key_wanted(0.0) == ("run-a", "L1") and g.key_wanted(0.5) is None  # asked, not again at once
    g.observe_state(7, 77, 0.0)
    # before the supervisor answers, not even the learner's sealed command drives: the plate stays level
    assert "holding level" in g.admit(runkey.seal(key, _cmd(1)), 0.05) and g.refused == {"key": 1}
    assert g.key_wanted(KEY_RETRY_S) == ("run-a", "L1")  # no answer yet: asked again
    g.set_key("run-a", "L1", key)
    assert g.key_wanted(2 * KEY_RETRY_S) is None
    assert g.admit(runkey.seal(key, _cmd(1)), 0.1) == ""
    # the learner's identity, run id and state with the next seq, copied: unsealed, or under another key
    other = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "run-a", "L1")
    g.observe_state(8, 88, 0.2)
    assert "MAC" in g.admit(_cmd(2, state_seq=8, capture=88), 0.25)
    assert "MAC" in g.admit(runkey.seal(other, _cmd(2, state_seq=8, capture=88)), 0.25)
    assert g.refused["mac"] == 2
    assert g.admit(runkey.seal(key, _cmd(2, state_seq=8, capture=88)), 0.3) == ""  # no seq used up by them
    # a failed MAC makes the gate ask again (the learner may have agreed a new key), within the retry bound
    g.observe_schedule(_Sched(), 2.5)  # the supervisor's next Schedule
    assert g.key_wanted(2.5) == ("run-a", "L1")
    # a new learner of the run: its key is asked for, its commands wait for it
    g.observe_schedule(_Sched(learner="L2"), 3.0)
    assert g.key_wanted(3.0) == ("run-a", "L2")
    g.observe_state(9, 99, 3.0)
    assert "holding level" in g.admit(_cmd(1, state_seq=9, capture=99, sender="L2"), 3.05)


def test_actuation_fetches_the_run_key_from_the_supervisor_without_waiting_for_it(service, cfg):
    """The service's helper thread asks the supervisor's queryable; the loop goes on (holding) meanwhile."""
    from services.actuation.safety import Mode
    from shared import runkey
    from shared.bus import answer_requests
    from shared.topics import query_key

    act, bus, pubs, alerts = service
    clk = act.fake_clock
    key = runkey.derive(runkey.KeyPair(), runkey.KeyPair().public, "r1", "L1")
    asked = []

    def supervisor(req):
        asked.append(req)
        pair = runkey.KeyPair()
        wrapping = runkey.derive(pair, req["dh"], "r1", "actuation:L1")
        return {"run_id": "r1", "learner": "L1", "dh": pair.public, "key": runkey.wrap(key, wrapping)}

    q = act.test_session.declare_queryable(query_key("unit"))
    try:
        _send(act, pubs["schedule"], schemas.Schedule(run_id="r1", phase="train", learner="L1"), act.sub_schedule)
        seq = iter(range(1, 100))

        def command(state_seq: int, sealed: bool = True):
            act._states.append((state_seq, state_seq * 11, clk.t))
            c = schemas.Command(seq=next(seq), action=(0.5, 0.5), source="learner", run_id="r1", sender="L1",
                                state_seq=state_seq, state_capture_ns=state_seq * 11)
            act._cmds.append((runkey.seal(key, c) if sealed else c, clk.t))

        command(1)
        assert act.step(clk.t).mode is Mode.HOLD and act.gate.refused == {"key": 1}  # not answered yet
        assert _wait_for(lambda: (answer_requests(q, supervisor, logging.getLogger("test")), bool(asked))[1])
        assert _wait_for(lambda: len(act._key_done) > 0)
        clk.t += 0.01
        command(2)
        assert act.step(clk.t).mode is Mode.TRACK
        clk.t += 0.01
        command(3, sealed=False)  # a copy of the learner without the MAC
        act.step(clk.t)
        assert act.gate.refused.get("mac") == 1
    finally:
        q.undeclare()


def test_an_older_supervisor_that_knows_no_run_key_leaves_the_sender_check_as_it_was(service, cfg):
    from services.actuation.safety import Mode
    from shared.bus import answer_requests
    from shared.topics import query_key

    act, bus, pubs, alerts = service
    clk = act.fake_clock
    asked = []

    def old_supervisor(req):
        asked.append(req)
        raise ValueError(f"unknown op {req.get('op')!r}; one of start, status, pause, resume, stop, eval, fault")

    q = act.test_session.declare_queryable(query_key("unit"))
    try:
        _send(act, pubs["schedule"], schemas.Schedule(run_id="r1", phase="train", learner="L1"), act.sub_schedule)
        act.step(clk.t)
        assert _wait_for(lambda: (answer_requests(q, old_supervisor, logging.getLogger("test")), bool(asked))[1])
        assert _wait_for(lambda: len(act._key_done) > 0)
        clk.t += 0.01
        act._states.append((1, 11, clk.t))
        act._cmds.append((schemas.Command(seq=1, action=(0.5, 0.5), source="learner", run_id="r1", sender="L1",
                                          state_seq=1, state_capture_ns=11), clk.t))
        assert act.step(clk.t).mode is Mode.TRACK  # unsealed, as before run keys
    finally:
        q.undeclare()


def test_a_chain_service_whose_session_ends_holds_the_plate_at_once(service, cfg, caplog):
    """SIGKILL of the learner, perception or the supervisor ends its session, and its liveliness token
    with it: actuation holds level on that, not a command timeout later; the supervisor's death also
    voids its last Schedule, so the learner's next commands drive nothing until a new one arrives."""
    from services.actuation.safety import Mode
    from shared.bus import declare_alive

    act, bus, pubs, alerts = service
    clk = act.fake_clock
    act.gate.set_key("r1", "L1", None)  # no supervisor here to hand over a run key: as an older one, none
    _send(act, pubs["schedule"], schemas.Schedule(run_id="r1", phase="train", learner="L1"), act.sub_schedule)
    seq = iter(range(1, 100))

    def command(state_seq: int) -> None:
        act._states.append((state_seq, state_seq * 11, clk.t))
        act._cmds.append((schemas.Command(seq=next(seq), action=(0.5, 0.5), source="learner", run_id="r1",
                                          sender="L1", state_seq=state_seq, state_capture_ns=state_seq * 11), clk.t))

    command(1)
    assert act.step(clk.t).mode is Mode.TRACK
    for name in ("learner", "perception"):
        tok = declare_alive(act.test_session, "unit", name)
        clk.t += 0.01
        command(2 if name == "learner" else 3)
        assert act.step(clk.t).mode is Mode.TRACK
        tok.undeclare()
        assert _wait_for(lambda: len(act._deaths) > 0)
        clk.t += 0.01  # well inside the 0.2 s command timeout
        d = act.step(clk.t)
        assert d.mode is Mode.HOLD, name
        assert f"the {name}'s session ended: holding level" in caplog.text  # an Alert on the bus too
        clk.t += 0.01
        command(4 if name == "learner" else 5)  # the service is back: its commands drive again
        assert act.step(clk.t).mode is Mode.TRACK
    tok = declare_alive(act.test_session, "unit", "supervisor")
    tok.undeclare()
    assert _wait_for(lambda: len(act._deaths) > 0)
    clk.t += 0.01
    assert act.step(clk.t).mode is Mode.HOLD
    clk.t += 0.01
    command(6)  # the learner still has the dead supervisor's Schedule: it drives nothing
    assert act.step(clk.t).mode is Mode.HOLD and act.gate.refused.get("no_run") == 1
    clk.t += 0.01
    _send(act, pubs["schedule"], schemas.Schedule(run_id="r1", phase="train", learner="L1"), act.sub_schedule)
    clk.t += 0.01
    command(7)
    assert act.step(clk.t).mode is Mode.TRACK


def test_an_outsider_at_30_hz_never_drives_the_plate_during_a_run(service, cfg):
    act, bus, pubs, alerts = service
    clk = act.fake_clock
    _send(act, pubs["schedule"], schemas.Schedule(run_id="r1", phase="train", learner="L1"), act.sub_schedule)
    act.step(clk.t)
    n = len(bus.writes)
    for _ in range(30):
        clk.t += 1 / 30
        _send(act, pubs["command"], schemas.Command(action=(1.0, 1.0), source="learner", run_id="r1",
                                                    sender="outsider"), act.sub_command)
        _send(act, pubs["command"], schemas.Command(action=(1.0, 1.0), source="teleop"), act.sub_command)
        act.step(clk.t)
    assert act.counters["commands"] == 0 and act.counters["refused"] == 60
    level = tuple(act.chain.level_ticks().tolist())
    assert all(w == level for w in bus.writes[n:])  # only level (hold) goals were written
    assert _wait_for(lambda: alerts.latest() is not None and "refused" in alerts.latest().message)


def test_telemetry_and_fault_checks_keep_their_schedule_under_a_spoofed_clock(cfg):
    """The reproduction: `pub clock` with 1.9e18 ns at 2 kHz used to stop telemetry for good, so a later
    servo error was never seen and `clear` did nothing. Now: telemetry at its rate, the fault latched."""
    from services.actuation.service import Actuation
    from shared.bus import Publisher, Subscriber, open_session
    from shared.clock import RateClock

    with open_session(connect=(), mode="peer") as session:
        bus = FakeServoBus()
        clock = RateClock()
        clock_sub = Subscriber(session, "clock", "spoof", on_msg=lambda m: clock.on_tick(m.sim_time_ns))
        act = Actuation(cfg, bus, session, "spoof", clock=clock)
        pub = Publisher(session, "clock", "spoof")
        stop = threading.Event()
        th = threading.Thread(target=act.run, args=(stop,))
        try:
            act.start()
            th.start()
            ev = threading.Event()
            for _ in range(600):  # 0.6 s of spoofed ticks
                pub.put(schemas.Clock(sim_time_ns=1_900_000_000_000_000_000))
                ev.wait(0.001)
            n0 = act.counters["telemetry"]
            ev.wait(1.0)
            assert act.counters["telemetry"] - n0 >= 0.5 * cfg.actuation.telemetry_hz  # 10 Hz: >= 5 in 1 s
            bus.inject_error(2, 0x20)
            assert _wait_for(lambda: act.safety.faulted and bus.torque == [False] * 6, timeout_s=3.0)
            bus.reboot(2)  # the operator fixed it; `clear` brings the servos back
            Publisher(session, "fault", "spoof").put(schemas.Fault(kind="clear"))
            assert _wait_for(lambda: not act.safety.faulted and bus.torque == [True] * 6, timeout_s=3.0)
        finally:
            stop.set()
            th.join(5)
            act.shutdown()
            act.close()
            clock_sub.close()
            pub.close()
