"""The actuation service: commands from the bus → CommandChain → servo goals, with safety on its own thread.

Zenoh callbacks only hand over (each command and state with its arrival
time, the latest schedule, a queue of faults, an Event to wake the loop);
everything else happens in ``Actuation.run`` on the caller's thread. Torque goes
off on every exit path — stop request, signal, exception — for every servo,
each tried even if another fails.

During a run whose learner agreed a run key with the supervisor (``shared.runkey``), a helper thread
asks the supervisor for that key (``{"op": "run_key"}``, by a Diffie-Hellman of its own) so that the
gate can check each learner command's MAC; the loop never waits for the answer.

Nothing on the bus can stop the service's safety: the watchdogs count on its
own clock (monotonic; in simulation a ``RateClock`` that only takes its rate
from the sim's clock), telemetry and hardware-error reads run on the wall's
monotonic clock, every command passes ``CommandGate``, and each servo's own bus
watchdog (armed at start) stops it when no packet reaches it for
``actuation.bus_watchdog_ms``, so a dead or stalled actuation leaves no servo
driving toward its last goal.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np

from services.actuation.chain import CommandChain
from services.actuation.safety import CommandGate, Decision, Mode, Safety, hw_error_summary, slew
from services.actuation.servo_bus import (
    MODE_EXTENDED_POSITION,
    ServoBus,
    ServoBusError,
    ServoReadings,
    usb_latency_timer_ms,
    watchdog_units,
)
from shared import schemas
from shared.config import Config

log = logging.getLogger("softstewart.actuation")

CHAIN_SERVICES = ("perception", "learner", "supervisor")  # whose death holds the plate at once
LOOP_PERIOD_S = 0.005  # wake-up period while the hold ramp moves the plate: a smooth ramp to level
IDLE_PERIOD_S = 0.025  # otherwise: the keep-alive's period at the default watchdog; an idle loop has nothing to do sooner
HOLD_REWRITE_S = 0.5  # a level plate's goals are re-sent this often (a rebooted servo forgets them)
KEEPALIVE_FRACTION = 0.25  # the bus is never quiet longer than this fraction of the servos' bus watchdog
FAULTS_PER_STEP = 8  # a flood of Fault messages cannot keep the loop from its commands and reads
RECOVER_MIN_GAP_S = 1.0  # a `clear` reboots the servos at most this often (wall clock)
KEY_REQUEST_TIMEOUT_S = 1.0
_NO_ANSWER = object()


def fetch_run_key(session, rig: str, run_id: str, learner: str, timeout_s: float = KEY_REQUEST_TIMEOUT_S):
    """The key of run ``run_id`` with ``learner`` from the supervisor (unwrapped from its answer to a
    Diffie-Hellman of this side's); None when it offers none (an older supervisor, or an older learner's
    run); ``_NO_ANSWER`` when it gave no usable answer (none, another run or learner): ask again later."""
    from shared import runkey
    from shared.bus import BusError, request
    from shared.topics import query_key

    pair = runkey.KeyPair()
    try:
        rep = request(session, query_key(rig), {"op": "run_key", "run_id": run_id, "dh": pair.public}, timeout_s)
    except BusError:
        return _NO_ANSWER
    if not rep.get("ok"):
        # an older supervisor knows no such op: it offers no key, and the sender check is all there is
        return None if "unknown op" in str(rep.get("error", "")) else _NO_ANSWER
    if rep.get("run_id") != run_id or rep.get("learner") != learner:
        return _NO_ANSWER  # it drives another run or learner than the Schedule we hold named
    if rep.get("key") is None:
        return None
    try:
        return runkey.unwrap(rep["key"], runkey.derive(pair, rep.get("dh"), run_id, "actuation:" + learner))
    except (ValueError, TypeError):
        return _NO_ANSWER


class Actuation:
    """One actuation service instance over a ``ServoBus`` and an open zenoh session.

    ``run(stop)`` blocks until ``stop`` is set; ``counters`` tells what happened
    (goal writes, holds, faults, dropped payloads) for logs and tests.
    """

    def __init__(
        self,
        cfg: Config,
        bus: ServoBus,
        session,
        rig: str,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.monotonic,
    ):
        from shared.bus import Publisher, Subscriber, declare_alive
        from shared.topics import liveliness_key

        self.cfg = cfg
        self.act = cfg.actuation
        self.bus = bus
        self.clock = clock  # watchdogs: monotonic, or a RateClock at the sim's (bounded) rate
        self.wall = wall  # telemetry, hardware-error reads and bus keep-alive: never the bus's
        self.chain = CommandChain(cfg.actuation, cfg.geometry)
        self.safety = Safety(cfg.actuation)
        self.gate = CommandGate(cfg.actuation, cfg.task.control_hz)
        self.watchdog_units = watchdog_units(cfg.actuation.bus_watchdog_ms)
        self.counters = {
            "goal_writes": 0,
            "commands": 0,
            "holds": 0,
            "faults": 0,
            "bus_errors": 0,
            "telemetry": 0,
            "dropped": 0,
            "refused": 0,
            "watchdog_trips": 0,
        }
        self.goal_ticks: tuple[int, ...] = ()
        self.torque_on = False
        self._wake = threading.Event()
        self._faults: queue.Queue[schemas.Fault] = queue.Queue(maxsize=100)
        self._mode = Mode.HOLD
        self._last_cmd_t: float | None = None
        self._last_admit_t: float | None = None  # arrival of the newest admitted command
        self._cmds: deque = deque(maxlen=256)  # (command, arrival) not yet judged
        self._states: deque = deque(maxlen=256)  # (seq, capture ns, arrival) for the gate
        self._last_write_t = -1e9
        self._last_tx_w = -1e9  # wall time of the last packet sent to every servo
        self._last_recover_w = -1e9
        self._hold_t = 0.0
        self._bus_failures = 0
        self.bus_lost = ""  # set when the bus keeps failing: the loop ends, the service exits non-zero
        self._alert_times: dict[str, float] = {}

        # arrival times on the service's own clock (wall, or the sim's when it follows the sim clock)
        self._rx_t: dict[str, float | None] = {"state": None, "schedule": None}
        self._dropped_seen = 0
        self.sub_command = Subscriber(session, "command", rig, on_msg=self._on_command)
        self.sub_state = Subscriber(session, "state", rig, on_msg=self._on_state)
        self.sub_fault = Subscriber(session, "fault", rig, on_msg=self._on_fault)
        self.sub_schedule = Subscriber(session, "schedule", rig, on_msg=self._on_schedule)
        self.pub_telemetry = Publisher(session, "telemetry", rig)
        self.pub_alert = Publisher(session, "alert", rig)
        self.token = declare_alive(session, rig, "actuation")
        # a control-chain service whose session ends (its liveliness token goes: at once on SIGKILL,
        # the kernel closes its socket) holds the plate now, not a command timeout later
        self._deaths: deque = deque()  # (service, when) not yet acted on
        self._live_sub = session.liveliness().declare_subscriber(liveliness_key(rig, "*"), self._on_liveliness)
        # the run key: the loop hands a (run, learner) to the helper thread, which asks the supervisor
        self._key_jobs: queue.Queue[tuple[str, str]] = queue.Queue(maxsize=1)
        self._key_done: deque = deque()  # (run, learner, key or None) not yet given to the gate
        self._closing = threading.Event()
        self._key_thread = threading.Thread(target=self._key_worker, args=(session, rig), name="actuation-run-key",
                                            daemon=True)
        self._key_thread.start()

    def _key_worker(self, session, rig: str) -> None:
        while not self._closing.is_set():
            try:
                run_id, learner = self._key_jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                key = fetch_run_key(session, rig, run_id, learner)
            except Exception:  # a closing session, say: asked again later
                log.exception("asking the supervisor for the run key failed")
                continue
            if key is not _NO_ANSWER:
                self._key_done.append((run_id, learner, key))
                self._wake.set()

    def _on_command(self, m: schemas.Command) -> None:
        self._cmds.append((m, self.clock()))
        self._wake.set()

    def _on_liveliness(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE and name in CHAIN_SERVICES:
            self._deaths.append((name, self.clock()))
            self._wake.set()

    def _on_state(self, m: schemas.State) -> None:
        t = self.clock()
        self._rx_t["state"] = t
        self._states.append((m.seq, m.capture_stamp_ns, t))

    def _on_schedule(self, m: schemas.Schedule) -> None:
        self._rx_t["schedule"] = self.clock()

    def _age(self, name: str, now: float) -> float:
        t = self._rx_t[name]
        return float("inf") if t is None else max(0.0, now - t)

    def _check_dropped(self, now: float) -> None:
        subs = (self.sub_command, self.sub_state, self.sub_fault, self.sub_schedule)
        dropped = sum(s.dropped for s in subs)
        self.counters["dropped"] = dropped
        if dropped > self._dropped_seen:
            last = "; ".join(s.last_error for s in subs if s.last_error)
            if self.alert(
                "warning", f"dropped {dropped} undecodable payload(s) so far: {last}", now, key="dropped"
            ):
                self._dropped_seen = dropped

    def _on_fault(self, f: schemas.Fault) -> None:
        try:
            self._faults.put_nowait(f)
        except queue.Full:
            pass
        self._wake.set()

    # -- bus side -----------------------------------------------------------------------------

    def start(self) -> None:
        """Ping, extended position mode, level goals, torque on. Raises ServoBusError."""
        port = getattr(self.bus, "port_name", "")
        latency = usb_latency_timer_ms(port) if port else None
        if latency is not None and latency > 1:
            self.alert(
                "warning",
                f"{port}: USB latency timer is {latency} ms, adding that to every servo reply; set it to 1 ms "
                f"(echo 1 | sudo tee /sys/bus/usb-serial/devices/{os.path.basename(os.path.realpath(port))}/latency_timer)",
                self.clock(),
            )
        models = self.bus.ping_all()
        log.info("servos %s answer (models %s)", list(models), sorted(set(models.values())))
        readings = self.bus.read()
        if readings.any_error:
            # left over from before this start (starting the service is the operator's reset)
            log.warning("rebooting servos in error: %s", hw_error_summary(readings.ids, readings.hw_error))
            for i, e in zip(readings.ids, readings.hw_error, strict=True):
                if e:
                    self.bus.reboot(i)
            time.sleep(0.05)
        errors = self.bus.set_bus_watchdog(0)  # fired under a dead actuation: it refuses goals until cleared
        if errors:
            raise ServoBusError("bus watchdog: " + "; ".join(errors))
        self.bus.setup(MODE_EXTENDED_POSITION, self.act.profile_velocity)
        self._arm_watchdog()
        self._write(self.chain.hold_level(), self.clock())
        errors = self.bus.set_torque(True)
        if errors:
            raise ServoBusError("torque on failed: " + "; ".join(errors))
        self.torque_on = True

    def _arm_watchdog(self, clear_first: bool = False) -> None:
        """Clear (write 0) and arm every servo's bus watchdog. Raises ServoBusError."""
        errors = self.bus.set_bus_watchdog(0) if clear_first or not self.watchdog_units else []
        if self.watchdog_units and not errors:
            errors = self.bus.set_bus_watchdog(self.watchdog_units)
        if errors:
            raise ServoBusError("bus watchdog: " + "; ".join(errors))
        self._last_tx_w = self.wall()

    def shutdown(self) -> list[str]:
        """Torque off every servo (each tried); returns the errors."""
        errors = self.bus.set_torque(False)
        self.torque_on = False
        for e in errors:
            log.error("torque off failed: %s", e)
        return errors

    def _write(self, ticks: np.ndarray, now: float) -> None:
        goals = tuple(int(t) for t in ticks)
        try:
            self.bus.write_goals(goals)
        except ServoBusError as e:
            self._bus_failed(f"goal write failed: {e}", now)
            return
        self.goal_ticks = goals
        self._last_write_t = now
        self._last_tx_w = self.wall()
        self.counters["goal_writes"] += 1

    def _bus_failed(self, what: str, now: float) -> None:
        self.counters["bus_errors"] += 1
        self._bus_failures += 1
        self.alert("error", what, now, key="bus")
        if self._bus_failures >= self.act.bus_failures_to_fault and not self.bus_lost:
            self.bus_lost = f"{self._bus_failures} bus failures in a row, last: {what}"
            self._enter_fault(f"servo bus lost ({self.bus_lost})", now)

    def _enter_fault(self, reason: str, now: float) -> None:
        self.safety.latch(reason)
        self.counters["faults"] += 1
        errors = self.shutdown()
        extra = f" (torque off failed: {'; '.join(errors)})" if errors else ""
        self.alert("error", f"torque off on all servos: {reason}{extra}", now, key="fault", min_gap_s=0.0)

    def alert(self, level: str, message: str, now: float, key: str = "", min_gap_s: float = 1.0) -> bool:
        """Publish an Alert (and log it); the same ``key`` at most once per ``min_gap_s``. True if sent."""
        k = key or message
        if now - self._alert_times.get(k, -1e9) < min_gap_s:
            return False
        self._alert_times[k] = now
        getattr(log, {"info": "info", "warning": "warning"}.get(level, "error"))(message)
        self.pub_alert.put(schemas.Alert(source="actuation", level=level, message=message))
        return True

    # -- faults from the bus -------------------------------------------------------------------

    def _apply_fault(self, f: schemas.Fault, now: float) -> None:
        if f.kind == "buckle":
            ids = f.servo_ids or self.act.buckle_servo_ids
            try:
                self.chain.set_buckle(ids)
            except ValueError as e:
                self.alert("warning", f"buckle fault ignored: {e}", now)
                return
            self.alert("info", f"buckle: neutral offsets on servos {list(ids)}", now, min_gap_s=0.0)
            self._last_write_t = -1e9  # a held plate gets the new neutrals now
        elif f.kind == "clear":
            self.chain.clear_offsets()
            self._last_write_t = -1e9
            if self.safety.faulted:
                if self.wall() - self._last_recover_w < RECOVER_MIN_GAP_S:
                    return  # a flood of clears must not keep the servos rebooting
                self._last_recover_w = self.wall()
                self._recover(now)
            else:
                self.alert("info", "clear: neutral offsets removed", now, min_gap_s=0.0)
        # cut, wear and servo_error are the sim's (the plant changes; actuation sees the consequences)

    def _recover(self, now: float) -> None:
        """After a fault: reboot the servos in error, set them up again, level goals, torque on."""
        try:
            readings = self.bus.read()
            for i, e in zip(readings.ids, readings.hw_error, strict=True):
                if e:
                    self.bus.reboot(i)
            time.sleep(0.05)  # a servo needs a moment after a reboot before it answers
            self.bus.setup(MODE_EXTENDED_POSITION, self.act.profile_velocity)
            self._arm_watchdog(clear_first=True)
            readings = self.bus.read()
            if readings.any_error:
                raise ServoBusError(hw_error_summary(readings.ids, readings.hw_error))
            self._write(self.chain.hold_level(), now)
            errors = self.bus.set_torque(True)
            if errors:
                raise ServoBusError("; ".join(errors))
        except ServoBusError as e:
            self.shutdown()
            self.alert("error", f"clear failed, servos stay off: {e}", now, key="fault", min_gap_s=0.0)
            return
        self.torque_on = True
        self.safety.clear()
        self._bus_failures = 0
        self._mode = Mode.HOLD
        self.alert(
            "info",
            "fault cleared: servos rebooted, torque on, holding level",
            now,
            key="fault",
            min_gap_s=0.0,
        )

    # -- the loop -----------------------------------------------------------------------------

    def _telemetry(self, now: float, decision: Decision) -> None:
        try:
            r: ServoReadings = self.bus.read()
        except ServoBusError as e:
            self._bus_failed(f"telemetry read failed: {e}", now)
            return
        self._bus_failures = 0
        self._last_tx_w = self.wall()
        if r.any_error and self.safety.observe_hw_error(r.ids, r.hw_error):
            self._enter_fault(self.safety.fault_reason, now)
        elif any(r.watchdog_tripped) and self.torque_on:
            self._watchdog_tripped(r, now)
        self.counters["telemetry"] += 1
        self.pub_telemetry.put(
            schemas.ServoTelemetry(
                ids=r.ids,
                position_ticks=r.position_ticks,
                goal_ticks=self.goal_ticks,
                current_ma=r.current_ma,
                temperature_c=r.temperature_c,
                hw_error=r.hw_error,
                torque_on=all(r.torque_on),
                holding_level=self._mode is not Mode.TRACK,
            )
        )

    def step(self, now: float) -> Decision:
        """One pass of the control loop: faults, command admission, safety decision, goal write if due."""
        for _ in range(FAULTS_PER_STEP):
            try:
                self._apply_fault(self._faults.get_nowait(), now)
            except queue.Empty:
                break
        # the commands first, then the states: a state that arrives in between is seen before the
        # command that refers to it is judged
        cmds = [self._cmds.popleft() for _ in range(len(self._cmds))]
        while self._states:
            self.gate.observe_state(*self._states.popleft())
        sched = self.sub_schedule.latest()
        if sched is not None:
            self.gate.observe_schedule(sched, self._rx_t["schedule"] or now)
        while self._key_done:
            self.gate.set_key(*self._key_done.popleft())
        if (want := self.gate.key_wanted(now)) is not None:
            try:
                self._key_jobs.put_nowait(want)
            except queue.Full:  # the helper is still asking: this pair's turn comes after KEY_RETRY_S
                pass
        state = self.sub_state.latest()
        self.safety.observe_state(None if state is None else state.valid, self._age("state", now), now)
        cmd = None
        for c, t_rx in cmds:
            why = self.gate.admit(c, t_rx)
            if why:
                self.counters["refused"] += 1
                self.alert("warning", f"command refused: {why} ({self.counters['refused']} so far)", now,
                           key="refused")
            else:
                cmd, self._last_admit_t = c, t_rx
        while self._deaths:
            name, t_dead = self._deaths.popleft()
            if name == "supervisor":
                self.gate.forget_schedules(t_dead)  # its last Schedule names no current run any more
            if self._last_admit_t is not None and self._last_admit_t <= t_dead:
                self._last_admit_t, cmd = None, None  # hold level until a command after the death
            self.alert("warning", f"the {name}'s session ended: holding level", now, key=f"death-{name}")
        age = float("inf") if self._last_admit_t is None else max(0.0, now - self._last_admit_t)
        decision = self.safety.decide(now, age)
        if decision.mode is not self._mode:
            self._transition(decision, now)
        if decision.mode is Mode.TRACK and cmd is not None:
            dt = self.act.command_timeout_s if self._last_cmd_t is None else now - self._last_cmd_t
            dt = min(max(dt, 1e-3), self.act.command_timeout_s)
            self._last_cmd_t = now
            self.counters["commands"] += 1
            self._write(self.chain.command_to_ticks(cmd.action, dt), now)
        elif decision.mode is Mode.HOLD:
            self._hold_step(now)
        self._check_dropped(now)
        return decision

    def _watchdog_tripped(self, r: ServoReadings, now: float) -> None:
        """A servo's bus watchdog fired (this service was silent too long): clear, re-arm, hold level."""
        self.counters["watchdog_trips"] += 1
        ids = [i for i, t in zip(r.ids, r.watchdog_tripped, strict=True) if t]
        try:
            self._arm_watchdog(clear_first=True)
        except ServoBusError as e:
            self._bus_failed(f"re-arming the bus watchdog failed: {e}", now)
            return
        self.alert("warning", f"bus watchdog stopped servos {ids} (no packet for {self.act.bus_watchdog_ms} ms): "
                   "re-armed, holding level", now, key="watchdog")
        self._last_admit_t = None  # hold level until a fresh command arrives
        self._last_write_t = -1e9

    def _idle_s(self) -> float:
        """How long the loop may sleep when nothing arrives: short only while the hold ramp is moving."""
        ramping = self._mode is Mode.HOLD and bool(np.any(self.chain.tilt_rad))
        return LOOP_PERIOD_S if ramping else IDLE_PERIOD_S

    def _keepalive_due_w(self) -> float:
        """The wall time at which ``keepalive`` will write (infinity when it has nothing to keep alive)."""
        if not self.watchdog_units or not self.torque_on or not self.goal_ticks:
            return float("inf")
        return self._last_tx_w + KEEPALIVE_FRACTION * self.watchdog_units * 0.020

    def keepalive(self) -> None:
        """Re-send the goals when the bus has been quiet for a fraction of the servos' watchdog."""
        if self.wall() >= self._keepalive_due_w():
            try:
                self.bus.write_goals(self.goal_ticks)
            except ServoBusError as e:
                self._bus_failed(f"keep-alive write failed: {e}", self.clock())
                return
            self._last_tx_w = self.wall()

    def _transition(self, decision: Decision, now: float) -> None:
        prev, self._mode = self._mode, decision.mode
        if decision.mode is Mode.HOLD:
            self.counters["holds"] += 1
            self.chain.prev_action[:] = 0.0  # smoothing restarts from level
            self._hold_t = now
            if prev is Mode.TRACK:
                self.alert("warning", f"holding level: {decision.reason}", now, key="hold")
        elif decision.mode is Mode.TRACK:
            self._last_cmd_t = None
            if prev is Mode.HOLD and self.counters["commands"]:
                self.alert("info", "commands resumed", now, key="resume")

    def _hold_step(self, now: float) -> None:
        """Ramp the tilt to level within the rate limit; once level, re-send level goals now and then."""
        level = not np.any(self.chain.tilt_rad)
        if level and now - self._last_write_t < HOLD_REWRITE_S:
            return
        dt = min(max(now - self._hold_t, 0.0), 0.05)
        self._hold_t = now
        tilt = slew(self.chain.tilt_rad, np.zeros(2), self.act.tilt_rate_max_rad_s * max(dt, LOOP_PERIOD_S))
        self.chain.tilt_rad = tilt
        self._write(self.chain.tilt_to_ticks(*tilt), now)

    def run(self, stop: threading.Event) -> None:
        period_tel = 1.0 / self.act.telemetry_hz
        next_tel = self.wall()  # the wall's monotonic clock: no message can delay or stop these reads
        while not stop.is_set() and not self.bus_lost:
            w = self.wall()
            if self._wake.wait(max(0.0, min(self._idle_s(), next_tel - w, self._keepalive_due_w() - w))):
                self._wake.clear()
            now = self.clock()
            writes = self.counters["commands"]
            decision = self.step(now)
            # While commands stream, read telemetry right after a goal write, so that the bus is
            # free when the next command comes; overdue by a whole period, read anyway.
            just_wrote = self.counters["commands"] > writes
            w = self.wall()
            if w >= next_tel and (
                decision.mode is not Mode.TRACK or just_wrote or w >= next_tel + period_tel
            ):
                next_tel = max(next_tel + period_tel, w)
                self._telemetry(now, decision)
            self.keepalive()

    def close(self) -> None:
        from shared.bus import close_all

        self._closing.set()
        self._key_thread.join(timeout=KEY_REQUEST_TIMEOUT_S + 1.0)
        close_all(self.sub_command, self.sub_state, self.sub_fault, self.sub_schedule, self.pub_telemetry,
                  self.pub_alert, token=self.token)
        try:
            self._live_sub.undeclare()
        except Exception:
            pass


def serve(
    cfg: Config,
    port: str,
    connect: list[str],
    rig: str,
    stop: threading.Event,
    bus_factory=None,
    sim_clock: bool = False,
) -> int:
    """Open the bus and the session, run until ``stop``, torque off on every path. Returns an exit code.

    ``sim_clock``: the watchdogs count sim seconds: a ``RateClock`` runs at the sim clock's rate
    (bounded), never at its value; telemetry stays on the wall clock.

    Raises ``ServoBusError`` or ``BusError`` for problems found before the servos are powered
    (the CLI turns them into one-line errors with exit code 2).
    """
    from services.actuation.servo_bus import DynamixelServoBus
    from shared.bus import open_session

    act = cfg.actuation
    make_bus = bus_factory or (
        lambda: DynamixelServoBus(
            port, act.baud, [s.id for s in act.servos], min_timeout_ms=act.status_timeout_ms
        )
    )
    bus = make_bus()
    service = None
    try:
        session = open_session(connect=connect, zenoh_config=cfg.bus.zenoh_config or None, identity="actuation")
        with session:
            clock, clock_sub = time.monotonic, None
            if sim_clock:
                from shared.bus import Subscriber
                from shared.clock import RateClock

                clock = RateClock()
                clock_sub = Subscriber(session, "clock", rig, on_msg=lambda m: clock.on_tick(m.sim_time_ns))
            service = Actuation(cfg, bus, session, rig, clock=clock)
            try:
                service.start()
                log.info("actuation on %s: torque on, holding level until commands arrive", port)
                service.run(stop)
            finally:
                errors = service.shutdown()
                log.info(
                    "actuation stopped: torque off%s; counters %s",
                    " (with errors)" if errors else "",
                    service.counters,
                )
                service.close()
                if clock_sub is not None:
                    clock_sub.close()
            if service.bus_lost:
                log.error("servo bus lost: %s", service.bus_lost)
            return 1 if errors or service.bus_lost else 0
    finally:
        if service is None:  # never got as far as powering the servos, but be sure
            bus.set_torque(False)
        bus.close()
