"""The XM430's bus watchdog (address 98) as the emulator models it and as actuation arms and clears it."""

from __future__ import annotations

from services.sim import dynamixel_emu as dx


def _emu():
    clock = {"t": 0.0}
    servos = dx.IdealServos(clock=lambda: clock["t"])
    return dx.ServoBusEmulator(servos), servos, clock


def _write(emu, dxl_id, addr, data, now):
    reply = emu.receive(dx.build_packet(dxl_id, dx.INST_WRITE, bytes([addr, 0]) + bytes(data)), now)
    (st,) = dx.PacketParser().feed(reply, now)
    return st.params[0]


def _read1(emu, dxl_id, addr, now):
    reply = emu.receive(dx.build_packet(dxl_id, dx.INST_READ, bytes([addr, 0, 1, 0])), now)
    (st,) = dx.PacketParser().feed(reply, now)
    return st.params[1]


def test_an_armed_servo_left_without_packets_stops_where_it_is_and_refuses_goals_until_cleared():
    emu, servos, clock = _emu()
    assert _write(emu, 1, dx.ADDR_TORQUE_ENABLE, [1], 0.0) == 0
    assert _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [5], 0.0) == 0  # 5 × 20 ms
    assert _write(emu, 1, dx.ADDR_GOAL_POSITION, (4000).to_bytes(4, "little"), 0.0) == 0
    # packets every 50 ms keep it fed: the servo keeps moving to its goal
    for k in range(1, 4):
        clock["t"] = 0.05 * k
        assert _read1(emu, 1, dx.ADDR_BUS_WATCHDOG, clock["t"]) == 5
    # then silence for longer than 100 ms while the emulator keeps polling (every 20 ms, as PtyLink
    # does): it fires, and the physics' goal is where the servo is
    for k in range(1, 8):
        clock["t"] = 0.15 + 0.02 * k
        emu.poll(clock["t"])
    assert emu.watchdogs.trips == 1
    assert emu.watchdogs.trips == 1 and servos.goal[0] == round(servos.pos[0]) < 3500
    assert _read1(emu, 1, dx.ADDR_BUS_WATCHDOG, 0.30) == 0xFF  # reads -1
    assert _write(emu, 1, dx.ADDR_GOAL_POSITION, (3100).to_bytes(4, "little"), 0.31) == dx.ERR_DATA_RANGE
    assert _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [5], 0.32) == dx.ERR_DATA_RANGE  # cleared with 0 first
    assert _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [0], 0.33) == 0
    assert _write(emu, 1, dx.ADDR_GOAL_POSITION, (3100).to_bytes(4, "little"), 0.34) == 0
    assert servos.goal[0] == 3100
    # the other servos were never armed: silence does nothing to them
    assert _read1(emu, 2, dx.ADDR_BUS_WATCHDOG, 0.35) == 0 and emu.watchdogs.trips == 1
    assert _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [200], 0.36) == dx.ERR_DATA_RANGE  # 1..127 only


def test_an_emulator_that_could_not_run_does_not_fire_for_bytes_that_waited_in_the_pty():
    emu, _, _ = _emu()
    _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [5], 0.0)
    emu.poll(0.02)
    # the sim's thread was descheduled for 300 ms; the host's packets waited in the pty meanwhile
    assert _read1(emu, 1, dx.ADDR_BUS_WATCHDOG, 0.32) == 5 and emu.watchdogs.trips == 0
    for k in range(1, 8):  # then real silence, judged while the emulator runs: it fires
        emu.poll(0.32 + 0.02 * k)
    assert emu.watchdogs.trips == 1


def test_sync_writes_feed_the_watchdog_of_the_servos_they_list():
    emu, _, clock = _emu()
    for i in (1, 2):
        _write(emu, i, dx.ADDR_BUS_WATCHDOG, [3], 0.0)
    params = bytes([116, 0, 4, 0]) + bytes([1]) + (2048).to_bytes(4, "little")  # servo 1 only
    for k in range(1, 6):
        emu.receive(dx.build_packet(dx.BROADCAST_ID, dx.INST_SYNC_WRITE, params), 0.04 * k)
    assert emu.servo(1).table[dx.ADDR_BUS_WATCHDOG] == 3
    assert emu.servo(2).table[dx.ADDR_BUS_WATCHDOG] == 0xFF


def test_actuation_arms_the_watchdog_and_rearms_it_after_it_fired():
    from services.actuation.dry_bus import FakeServoBus
    from services.actuation.service import Actuation
    from services.actuation.servo_bus import watchdog_units
    from shared.bus import open_session
    from shared.config import load_config

    cfg = load_config("center")
    assert watchdog_units(cfg.actuation.bus_watchdog_ms) == 5 and watchdog_units(0) == 0
    assert watchdog_units(30) == 2 and watchdog_units(10_000) == 127
    with open_session(connect=(), mode="peer") as session:
        bus = FakeServoBus()
        bus.watchdog = [0xFF] * 6  # left fired by a previous actuation that died
        act = Actuation(cfg, bus, session, "wd")
        try:
            act.start()
            assert bus.watchdog == [5] * 6 and bus.torque == [True] * 6
            bus.trip_watchdog(3)
            act._telemetry(act.clock(), act.step(act.clock()))
            assert bus.watchdog == [5] * 6 and act.counters["watchdog_trips"] == 1
            assert not act.safety.faulted  # a stall of this service is not a servo fault
        finally:
            act.shutdown()
            act.close()


def test_a_late_poll_of_an_idle_line_still_fires_the_watchdog():
    """Nothing waited in the pty (the poll found the line idle): the silence was real, however late the
    emulator's thread got to look (on a loaded host it may wake 100 ms late, every time)."""
    emu, _, _ = _emu()
    _write(emu, 1, dx.ADDR_BUS_WATCHDOG, [5], 0.0)
    emu.poll(0.02)
    emu.poll(0.15)  # 130 ms late, the line idle: 150 ms of silence against a 100 ms watchdog
    assert emu.watchdogs.trips == 1 and _read1(emu, 1, dx.ADDR_BUS_WATCHDOG, 0.16) == 0xFF


def test_an_idle_actuation_sleeps_between_keepalives_and_never_leaves_the_bus_quiet():
    """With no command, a level plate's loop wakes for the keep-alive and telemetry only, not every
    5 ms (its CPU is taken from the learner's on a 2-core host), and the bus is never quiet for
    anywhere near the servos' watchdog."""
    import threading
    import time

    from services.actuation.dry_bus import FakeServoBus
    from services.actuation.service import KEEPALIVE_FRACTION, Actuation
    from shared.bus import open_session
    from shared.config import load_config

    cfg = load_config("center")
    with open_session(connect=(), mode="peer") as session:
        bus = FakeServoBus()
        act = Actuation(cfg, bus, session, "idle")
        tx: list[float] = []
        for name in ("write_goals", "read"):
            real = getattr(bus, name)

            def logged(*a, _real=real, **k):
                tx.append(time.monotonic())
                return _real(*a, **k)

            setattr(bus, name, logged)
        steps = [0]
        real_step = act.step

        def counted(now):
            steps[0] += 1
            return real_step(now)

        act.step = counted
        stop = threading.Event()
        try:
            act.start()
            t = threading.Thread(target=act.run, args=(stop,), daemon=True)
            t.start()
            time.sleep(0.3)  # the hold ramp (if any) and the first telemetry
            s0, n0, t0 = steps[0], len(tx), time.monotonic()
            time.sleep(1.0)
            wakes, t1 = steps[0] - s0, time.monotonic()
            stop.set()
            t.join(timeout=5.0)
        finally:
            stop.set()
            act.shutdown()
            act.close()
        quiet_s = KEEPALIVE_FRACTION * cfg.actuation.bus_watchdog_ms / 1000.0
        window = [x for x in tx[n0:] if t0 <= x <= t1]
        gaps = [b - a for a, b in zip(window, window[1:], strict=False)]
        assert len(window) >= 0.5 / quiet_s, f"{len(window)} packets in 1 s"
        # half the watchdog: a loaded host's late wake-ups stay far from stopping the servos
        assert max(gaps) < 0.5 * cfg.actuation.bus_watchdog_ms / 1000.0, f"the bus was quiet {max(gaps):.3f} s"
        assert wakes <= 60, f"{wakes} loop passes in 1 s with nothing to do"
