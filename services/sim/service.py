"""The simulated rig's process (`softstewart sim serve`): real time, as the lab rig looks to the other services.

The physics (``services.sim.physics.Rig``) runs on this process's main thread,
in real time (or ``--real-time-factor`` times it; 0: as fast as possible,
services then follow the published clock). Around it:

- servos: six XM430s emulated on a pseudo-terminal (``dynamixel_emu``), their
  goals, torque and errors wired to the Rig; ``--servo-link PATH`` names it;
- camera: frames rendered from the truth at ``camera.fps`` of sim time, with the plant's camera
  error: a randomised plant's calibration error drawn into the frames (``render.Renderer``) and
  its latency beyond the nominal one (``sim.measurement.delay_s``, which the real pipeline's own
  rendering, transfer and detection time stands for here) as a delay between a frame's capture and
  its delivery; like a webcam's, its stamp is the delivery's. The rig is drawn from the seed as
  the in-process env draws it (``physics.rig_rng``), so one seed is one plant on both paths;
- SimTruth and Clock on the bus; faults (``cut``, ``wear``, ``servo_error``) and
  evaluation releases from the bus applied between physics steps.

Sim time is published as wall-clock-like nanoseconds (the start's wall time
plus the simulated seconds), so at a real-time factor of 1 a service on the
wall clock and one following the sim clock agree.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque

from services.sim.dynamixel_emu import PtyLink, ServoBusEmulator, ServoReading
from shared import schemas
from shared.config import Config

log = logging.getLogger("softstewart.sim")

CLOCK_HZ = 200.0  # Clock messages per simulated second
TRUTH_HZ = 100.0  # SimTruth messages per simulated second
HW_OVERLOAD = 1 << 5  # default bits of a servo_error fault that names none


def camera_delay_s(cfg: Config, camera_error) -> float:
    """How long a frame takes from capture to delivery on the bus path: the plant's camera latency
    beyond the nominal one (0 for the nominal plant)."""
    if camera_error is None:
        return 0.0
    return max(0.0, float(camera_error.delay_s) - cfg.sim.measurement.delay_s)


class DelayedFrames:
    """What the camera captured, held until ``delay_s`` after its capture (pure: no bus, no clock)."""

    def __init__(self, delay_s: float):
        if not (delay_s >= 0 and math.isfinite(delay_s)):
            raise ValueError(f"frame delay must be a finite non-negative number of seconds, got {delay_s}")
        self.delay_s = float(delay_s)
        self._held: deque = deque()

    def capture(self, t_s: float, snapshot) -> None:
        self._held.append((t_s + self.delay_s, snapshot))

    def next_due_s(self) -> float:
        return self._held[0][0] if self._held else math.inf

    def due(self, t_s: float) -> list:
        """The snapshots due by ``t_s``, oldest first (removed)."""
        out = []
        while self._held and self._held[0][0] <= t_s:
            out.append(self._held.popleft()[1])
        return out

    def __len__(self) -> int:
        return len(self._held)


class RigServos:
    """The emulator's ``ServoBackend`` over the Rig; every Rig call holds ``lock`` (the physics steps under it)."""

    def __init__(self, rig, lock: threading.Lock):
        self.rig = rig
        self.lock = lock

    def set_goal_ticks(self, i: int, ticks: int) -> None:
        import numpy as np

        with self.lock:
            goals = np.array(self.rig.goal_ticks, dtype=np.int64)
            goals[i] = ticks
            self.rig.set_goal_ticks(goals)

    def set_torque(self, i: int, on: bool) -> None:
        with self.lock:
            self.rig.set_torque(i, on)

    def read(self, i: int) -> ServoReading:
        with self.lock:
            return ServoReading(
                position_ticks=int(self.rig.present_ticks()[i]),
                current_ma=float(self.rig.present_current_ma()[i]),
                temperature_c=int(round(float(self.rig.temperature_c()[i]))),
                hw_error=int(self.rig.hw_error()[i]),
            )

    def reboot(self, i: int) -> None:
        with self.lock:
            self.rig.clear_hw_error(i)


class SimServer:
    """The sim service over an open zenoh session; ``run(stop)`` blocks until ``stop`` is set."""

    def __init__(
        self,
        cfg: Config,
        session,
        rig_name: str,
        servo_link: str | None = None,
        seed: int | None = None,
        real_time_factor: float | None = None,
        camera: bool = True,
        start_xy_m: tuple[float, float] | None = None,
        clock_hz: float = CLOCK_HZ,
        truth_hz: float = TRUTH_HZ,
    ):
        from services.sim.physics import Rig, rig_rng
        from shared.bus import Publisher, Subscriber, declare_alive

        self.cfg = cfg
        self.rtf = cfg.sim.real_time_factor if real_time_factor is None else real_time_factor
        if not self.rtf >= 0:
            raise ValueError(f"real-time factor must be >= 0, got {self.rtf}")
        seed = cfg.sim.seed if seed is None else seed
        self.rig = Rig(cfg, rig_rng(seed))
        self.rig.place_puck(cfg.sim.start_xy_m if start_xy_m is None else start_xy_m)
        for i in range(6):
            self.rig.set_torque(i, False)  # servos power up with torque off
        self.lock = threading.Lock()
        self.ids = [s.id for s in cfg.actuation.servos]
        self.emulator = ServoBusEmulator(RigServos(self.rig, self.lock), self.ids)
        self.link = PtyLink(self.emulator, link=servo_link)
        self.epoch_ns = time.time_ns()
        self.periods = {"clock": 1.0 / clock_hz, "truth": 1.0 / truth_hz}
        self.renderer = None
        cam_err = self.rig.params.camera
        self.frames = DelayedFrames(camera_delay_s(cfg, cam_err))
        if camera:
            from services.sim.render import Renderer

            self.renderer = Renderer(cfg, seed=seed, camera_error=cam_err)
            self.periods["frame"] = 1.0 / cfg.camera.fps
        self.counters = {
            "frames": 0,
            "frames_dropped": 0,
            "truth": 0,
            "faults": 0,
            "releases": 0,
            "render_ms_max": 0.0,
        }
        self._events: queue.Queue = queue.Queue(maxsize=1000)
        self._dropped_seen = 0
        self._dropped_alert_t = -1e9
        clock = self.now_ns
        self.pub_clock = Publisher(session, "clock", rig_name, clock=clock)
        self.pub_truth = Publisher(session, "truth", rig_name, clock=clock)
        self.pub_frame = Publisher(session, "frame", rig_name, clock=clock) if camera else None
        self.pub_alert = Publisher(session, "alert", rig_name, clock=clock)
        self.sub_fault = Subscriber(session, "fault", rig_name, on_msg=self._hand_over)
        self.sub_release = Subscriber(session, "release", rig_name, on_msg=self._hand_over)
        self.token = declare_alive(session, rig_name, "sim")

    @property
    def port(self) -> str:
        return self.link.port

    def now_ns(self) -> int:
        return self.epoch_ns + int(round(self.rig.t_s * 1e9))

    def _hand_over(self, msg) -> None:
        try:
            self._events.put_nowait(msg)
        except queue.Full:
            pass

    # -- events from the bus, applied between physics steps --------------------------------------

    def _apply(self, msg) -> None:
        if isinstance(msg, schemas.Release):
            with self.lock:
                try:
                    self.rig.place_puck(msg.xy_m)
                except ValueError as e:
                    log.warning("release ignored: %s", e)
                    return
            self.counters["releases"] += 1
            return
        f: schemas.Fault = msg
        self.counters["faults"] += 1
        try:
            if f.kind == "cut":
                with self.lock:
                    self.rig.inject("cut", f.servo_ids or None)
                log.warning("fault: struts %s cut", list(f.servo_ids) or "default")
            elif f.kind == "wear":
                with self.lock:
                    self.rig.inject("wear", level=f.level)
                log.warning("fault: every strut worn to level %.2f", f.level)
            elif f.kind == "clear":
                with self.lock:
                    self.rig.inject("clear")
                log.warning("fault: struts restored")
            elif f.kind == "servo_error":
                if not f.servo_ids:
                    raise ValueError("servo_error names no servo (servo_ids is empty)")
                bits = f.error_bits or HW_OVERLOAD
                for sid in f.servo_ids:
                    if sid not in self.ids:
                        raise ValueError(f"no servo with id {sid}; servos are {self.ids}")
                with self.lock:
                    for sid in f.servo_ids:
                        self.rig.set_hw_error(self.ids.index(sid), bits)
                log.warning("fault: hardware error 0x%02x on servo(s) %s", bits, list(f.servo_ids))
            else:  # buckle: actuation's (neutral offsets); the physics shows the consequences
                log.info("fault %s: handled by actuation", f.kind)
        except ValueError as e:
            log.warning("fault ignored: %s", e)
            self.pub_alert.put(schemas.Alert(source="sim", level="warning", message=f"fault ignored: {e}"))

    def _check_dropped(self) -> None:
        """Say so (at most once a second) when undecodable payloads were dropped on our topics."""
        subs = (self.sub_fault, self.sub_release)
        dropped = sum(s.dropped for s in subs)
        now = time.monotonic()
        if dropped > self._dropped_seen and now - self._dropped_alert_t >= 1.0:
            self._dropped_seen, self._dropped_alert_t = dropped, now
            last = "; ".join(s.last_error for s in subs if s.last_error)
            log.warning("dropped %d undecodable payload(s) so far: %s", dropped, last)
            msg = f"dropped {dropped} undecodable payload(s) so far: {last}"
            self.pub_alert.put(schemas.Alert(source="sim", level="warning", message=msg))

    # -- publishing ---------------------------------------------------------------------------

    def _emit(self, what: str) -> None:
        if what == "clock":
            self.pub_clock.put(schemas.Clock(sim_time_ns=self.now_ns()))
            return
        with self.lock:
            truth = self.rig.truth()
            torque = tuple(bool(x) for x in self.rig.torque_on())
        if what == "truth":
            self.counters["truth"] += 1
            self.pub_truth.put(
                schemas.SimTruth(
                    sim_time_ns=self.now_ns(),
                    puck_xy_m=(float(truth.puck_xy_m[0]), float(truth.puck_xy_m[1])),
                    puck_vel_mps=(float(truth.puck_vel_mps[0]), float(truth.puck_vel_mps[1])),
                    plate_rpy_rad=tuple(float(v) for v in truth.plate_rpy_rad),
                    torque_on=torque,
                )
            )
        elif what == "frame":  # captured now, delivered after the camera's delay
            self.frames.capture(truth.t_s, (truth.plate_rpy_rad, truth.puck_xy_m, float(truth.plate_z_m)))
            self._deliver_frames()

    def _deliver_frames(self) -> None:
        for rpy, xy, z in self.frames.due(self.rig.t_s + self.rig.h / 2):
            t0 = time.perf_counter()
            img = self.renderer.render(rpy, xy, (0.0, 0.0, z))
            ms = (time.perf_counter() - t0) * 1e3
            self.counters["render_ms_max"] = max(self.counters["render_ms_max"], round(ms, 2))
            self.counters["frames"] += 1
            h, w = img.shape
            stamp = self.now_ns()
            self.pub_frame.put(schemas.Frame(capture_stamp_ns=stamp, width=w, height=h, data=img.tobytes()))

    # -- the loop -----------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        rig = self.rig
        h = rig.h
        next_t = {k: rig.t_s for k in self.periods}
        wall0, sim0 = time.monotonic(), rig.t_s
        self.epoch_ns = time.time_ns() - int(round(sim0 * 1e9))  # sim time starts at the wall time of now
        while not stop.is_set():
            while True:
                try:
                    self._apply(self._events.get_nowait())
                except queue.Empty:
                    break
            target = float("inf") if self.rtf == 0 else sim0 + (time.monotonic() - wall0) * self.rtf
            t_event = min(min(next_t.values()), self.frames.next_due_s())
            if target < t_event - h / 2:
                # ahead of the wall clock: sleep until the next event is due (bounded, so stop is seen)
                stop.wait(min(0.01, (t_event - target) / self.rtf))
                continue
            dt = t_event - rig.t_s
            if dt > h / 2:
                with self.lock:
                    rig.step(dt)
            now = rig.t_s
            if len(self.frames):
                self._deliver_frames()
            for what, t in next_t.items():
                if t <= now + h / 2:
                    period = self.periods[what]
                    behind = int((target - t) / period) if self.rtf and target != float("inf") else 0
                    if what == "frame" and behind >= 1:
                        # rendering fell behind real time: skip to the newest frame instead of a backlog
                        self.counters["frames_dropped"] += behind
                        next_t[what] = t + (behind + 1) * period
                    else:
                        next_t[what] = t + period
                    self._emit(what)
                    if what == "truth":
                        self._check_dropped()
            if self.rtf == 0:
                time.sleep(0)  # let the emulator thread at the Rig between steps

    def close(self) -> None:
        from shared.bus import close_all

        self.link.close()
        close_all(self.sub_fault, self.sub_release, self.pub_clock, self.pub_truth, self.pub_alert, self.pub_frame,
                  token=self.token)


def serve(
    cfg: Config,
    connect: list[str],
    rig_name: str,
    stop: threading.Event,
    **options,
) -> dict:
    """Run the sim service until ``stop``; returns its counters. Raises BusError / PtyLinkError / ValueError."""
    from shared.bus import open_session

    session = open_session(connect=connect, zenoh_config=cfg.bus.zenoh_config or None, identity="sim")
    with session:
        server = SimServer(cfg, session, rig_name, **options)
        try:
            log.warning("sim serving six servos on %s (real-time factor %g)", server.port, server.rtf)
            server.run(stop)
        finally:
            server.close()
        return server.counters
