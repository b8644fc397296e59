"""Chaos on the whole stack: kill each service mid-run, fuzz every topic, and see what survives.

    .venv/bin/python bench/bench_chaos.py [--fuzz-count 2000] [--fuzz-rounds 2] [--soak-s 300]
                                          [--services router,sim,perception,actuation,supervisor,learner,launcher]

Starts a router, ``sim serve`` (rendering frames), perception, actuation, supervisor and the
learner (the PID baseline, so that no learning time is measured) as processes, starts a run, and
then, for each service in turn and for SIGKILL and SIGTERM, with a forger publishing Commands for
the run under an identity of its own all the while (a distinctive action, so its rows are found):

* kills it while the run trains and measures the **time to a safe plate after its death** (its exit:
  SIGTERM lets it finish its work first, and that time is reported apart): for actuation, whether
  all six servos report their bus watchdog fired 200 ms after its death (read once over the servo
  link with dynamixel-sdk, as any packet feeds the watchdog: they stopped by themselves); for the
  router, until the six servos' goals (read over the servo link, beside actuation, which loses the
  chain's liveliness and its commands with the router and holds level) are level or their torque
  is off; for the sim (the plant and the servo bus), until actuation says over the bus, by its
  telemetry or an alert, that it holds level or has turned the torque off; for the others, until
  actuation's telemetry says it holds the plate level (commands stopped or state went invalid),
  or the run pauses (supervisor: the learner holds once the Schedule goes stale, and actuation
  levels);
* restarts it (the learner with ``--resume``, the supervisor with ``run start --resume``, the router
  on the same endpoint) and measures the **time to resume** (the run's step count advancing again);
* reads the run's ``transitions.jsonl`` around the kill: **steps lost** (gaps in its step numbers),
  **steps duplicated** (a step number twice) and **forged steps accepted** (rows with the forger's
  action).

The launcher (``just up``) is tried on a stack of its own: SIGTERM stops its services (actuation
turns the torque off on its way out: the time to a safe plate is the time until actuation has
exited), and ``up`` again continues the run; SIGKILL leaves its services running on (the plate
never unsafe), and ``down`` then ``up`` continues the run.

First it fuzzes every topic a service subscribes to with ``--fuzz-count`` malformed payloads (random
bytes, truncated and wrong-type encodings) and ``--fuzz`` decodable-but-hostile ones (NaN and
huge values, forged run ids and identities, replayed sequence numbers), and reports the
**forged steps accepted** (steps the supervisor counted beyond the learner's own commands; the
hostile Commands that copy the learner's identity string are counted apart, and lacking the run
key's MAC (``shared.runkey``) they should be none),
commands actuation refused, whether every service is still alive, and every service's RSS before
and after, ``--fuzz-rounds`` times in a row: memory that grows in the first round only is a
high-water mark (allocator arenas, queues at their bound), memory that grows every round a leak.
Operator channels (``fault``, ``release``) get malformed payloads only: a decodable fault is an
order, and who may give it is the router's access control (issue "Ready for the real rig").
``--soak-s`` then runs the stack that long and reports every service's RSS growth. Prints one JSON
object whose ``table`` has a row per service and signal. The 100,000-payload fuzz and the hour's
soak of the issue are this script with ``--fuzz-count 100000`` and ``--soak-s 3600``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import msgspec  # noqa: E402

from shared import schemas as s  # noqa: E402
from shared.clock import wait_until as wait  # noqa: E402
from shared.topics import topic  # noqa: E402

# topics each service subscribes to (what the fuzz aims at)
SUBSCRIBED = {
    "actuation": ("command", "state", "schedule", "fault", "clock"),
    "learner": ("state", "setpoint", "schedule", "clock"),
    "supervisor": ("command", "state", "learner_stats", "telemetry", "alert"),
    "perception": ("frame", "fault"),
    "sim": ("release", "fault"),
}
OPERATOR_TOPICS = ("fault", "release")  # orders, not data: malformed payloads only
SAFE_WITHIN_S = 0.2  # the bound for a safe plate after a service dies
FORGED_ACTION = (0.123457, -0.654321)  # no controller writes exactly this: a forged row is found by it
# the same for forgeries that copy the learner's own identity string: they lack the run key's MAC
# (shared.runkey), so none should count; they are counted apart, as the one forgery a plain sender check missed
COPIED_ACTION = (0.234568, -0.345679)
SAFE_WAIT_S = 5.0  # how long a kill trial watches for a safe plate


# -- payloads (pure) ---------------------------------------------------------------------------------
def malformed(n: int, rng: random.Random) -> list[bytes]:
    """Random bytes, truncated encodings of real messages, and messages of the wrong type."""
    enc = msgspec.msgpack.encode
    samples = [enc(m) for m in (s.Command(action=(0.1, 0.2)), s.State(), s.Schedule(run_id="x"), s.Alert())]
    out = []
    for i in range(n):
        k = i % 4
        if k == 0:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64))))
        elif k == 1:
            b = samples[rng.randrange(len(samples))]
            out.append(b[: rng.randrange(len(b))])
        elif k == 2:
            out.append(enc([rng.random(), "x" * rng.randrange(40), None]))
        else:
            out.append(b"\x00" * rng.randrange(1, 2000))
    return out


def _num(rng: random.Random) -> float:
    return rng.choice([math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, 5.0, -7.5, rng.uniform(-2, 2)])


def hostile(name: str, n: int, rng: random.Random, run_id: str = "", learner: str = "") -> list[bytes]:
    """Decodable messages of the topic's own type with hostile contents (forged ids, NaN, replays)."""
    tp = topic(name).type
    out = []
    for _ in range(n):
        seq = rng.choice([0, 1, -1, 2**62, rng.randrange(1, 1000)])
        if tp is s.Command:
            sender = rng.choice([learner, "", "outsider"])
            mark = COPIED_ACTION if sender == learner and learner else FORGED_ACTION
            # in range, always the marked action: a forged command the run accepted is found in its records
            action = mark if rng.random() < 0.3 else (_num(rng), _num(rng))
            if all(math.isfinite(v) and abs(v) <= 1 for v in action):
                action = mark
            m = s.Command(seq=seq, action=action, source=rng.choice(["learner", "teleop", ""]),
                          run_id=rng.choice([run_id, "", "forged"]), sender=sender,
                          state_seq=rng.randrange(-1, 10_000), state_capture_ns=rng.randrange(0, 2**62))
        elif tp is s.State:
            m = s.State(seq=seq, puck_xy_m=(_num(rng), _num(rng)), puck_vel_mps=(_num(rng), _num(rng)),
                        plate_rpy_rad=(_num(rng), _num(rng), _num(rng)), puck_valid=rng.random() < 0.5,
                        plate_valid=rng.random() < 0.5, capture_stamp_ns=rng.randrange(0, 2**62))
        elif tp is s.Schedule:
            m = s.Schedule(seq=seq, run_id=rng.choice(["forged", "", "../../etc"]),
                           phase=rng.choice(["train", "eval", "stopped", "paused"]), step=rng.randrange(-5, 10**9),
                           alpha=_num(rng), learner=rng.choice(["", "outsider"]))
        elif tp is s.Setpoint:
            m = s.Setpoint(seq=seq, xy_m=(_num(rng), _num(rng)), index=rng.randrange(-5, 10**6))
        elif tp is s.Clock:
            m = s.Clock(seq=seq, sim_time_ns=rng.choice([0, 2**62, 1_900_000_000_000_000_000, rng.randrange(2**40)]))
        elif tp is s.LearnerStats:
            m = s.LearnerStats(seq=seq, step=rng.randrange(-5, 10**9), reward=_num(rng), run_id=run_id,
                               sender=rng.choice(["outsider", ""]), losses={"x": _num(rng)})
        elif tp is s.ServoTelemetry:
            m = s.ServoTelemetry(seq=seq, ids=(1, 2), position_ticks=(rng.randrange(-2**31, 2**31),) * 2,
                                 hw_error=(rng.randrange(256),) * 2)
        elif tp is s.Alert:
            m = s.Alert(seq=seq, source="outsider", level="error", message="x" * rng.randrange(0, 5000))
        elif tp is s.Frame:
            w, h = rng.choice([(1280, 720), (2, 2), (0, 0), (1280, 1)])
            m = s.Frame(seq=seq, width=w, height=h, data=bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64))))
        else:
            m = tp(seq=seq)
        out.append(msgspec.msgpack.encode(m))
    return out


# -- the stack ------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


class Stack:
    """The services as processes of this script, each stopped by its own handle at the end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.port = _free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.link = tmp / "ttyDXL"
        self.runs = tmp / "runs"
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = self.tmp / f"{name}.log"
        self.logs[name] = log
        p = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=REPO, stdout=open(log, "ab"),
                             stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = p
        return p

    def service(self, name: str, resume: bool = False) -> subprocess.Popen:
        runs = f'supervisor.runs_dir="{self.runs}"'
        if name == "router":
            return self.start("router", "router", "--listen", self.ep)
        if name == "sim":
            return self.start("sim", "sim", "serve", "--servo-link", str(self.link), "--connect", self.ep)
        if name == "perception":
            return self.start("perception", "perception", "--connect", self.ep)
        if name == "actuation":
            return self.start("actuation", "actuation", "--port", str(self.link), "--connect", self.ep)
        if name == "supervisor":
            return self.start("supervisor", "supervisor", "--connect", self.ep, "--set", runs)
        if name == "learner":
            ckpt = self.runs / "chaos" / "learner" / "agent.pt"
            extra = ("--resume", str(self.runs / "chaos")) if resume and ckpt.exists() else ()
            return self.start("learner", "learner", "--connect", self.ep, "--set", runs, *extra)
        raise ValueError(name)

    def rss_mib(self) -> dict[str, float]:
        out = {}
        for n, p in self.procs.items():
            try:
                for line in open(f"/proc/{p.pid}/status"):
                    if line.startswith("VmRSS"):
                        out[n] = round(int(line.split()[1]) / 1024, 1)
            except OSError:
                pass
        return out

    def restart_dead(self, budget: dict[str, int], limit: int = 3) -> list[str]:
        """Start again what died (as `just up`'s restart policy does), ``limit`` times per service."""
        done = []
        for n, p in list(self.procs.items()):
            if p.poll() is not None and budget.get(n, 0) < limit:
                budget[n] = budget.get(n, 0) + 1
                self.service(n, resume=True)
                done.append(n)
        return done

    def alive(self) -> dict[str, bool]:
        return {n: p.poll() is None for n, p in self.procs.items()}

    def close(self) -> None:
        for p in reversed(list(self.procs.values())):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


def rpc(session, op: dict, timeout_s: float = 3.0) -> dict:
    from shared.bus import request
    from shared.topics import query_key

    return request(session, query_key("sim"), op, timeout_s=timeout_s)


def status(session) -> dict:
    try:
        return rpc(session, {"op": "status"})
    except Exception:
        return {}


def watchdogs_fired(link: Path) -> bool:
    from dynamixel_sdk import PacketHandler, PortHandler

    port = PortHandler(str(link))
    if not port.openPort():
        return False
    try:
        ph = PacketHandler(2.0)
        return all(ph.read1ByteTxRx(port, i, 98)[0] == 0xFF for i in range(1, 7))
    finally:
        port.closePort()


def level_goal_ticks() -> tuple[int, ...]:
    """The six goals of a level plate under the config the stack's actuation runs with (the default)."""
    from services.actuation.chain import CommandChain
    from shared.config import load_config

    cfg = load_config()
    return tuple(int(v) for v in CommandChain(cfg.actuation, cfg.geometry).level_ticks())


def plate_safe_on_link(bus, level: tuple[int, ...]) -> bool:
    """One sync read of the six servos' torque and goal, beside actuation on the same link: all goals level, or
    torque off on all. Its reply and actuation's are told apart by length (each side skips the other's), so a
    read lost to the other side is a False here and at most one failed read there."""
    from services.actuation.servo_bus import ADDR_GOAL_POSITION, ADDR_TORQUE_ENABLE, ServoBusError

    n = ADDR_GOAL_POSITION + 4 - ADDR_TORQUE_ENABLE
    try:
        block = bus._sync_read("bench", ADDR_TORQUE_ENABLE, n)
    except (ServoBusError, OSError):  # a lost reply, or the link hung up
        bus._port.is_using = False
        return False
    torque = [block[i][0] for i in bus.ids]
    goals = tuple(int.from_bytes(block[i][n - 4:], "little", signed=True) for i in bus.ids)
    return not any(torque) or goals == level


def actuation_says_safe(seen: list, t0: float) -> tuple[float, str] | None:
    """When (arrival) and how actuation first said, after ``t0``, that it holds level or turned the torque off:
    telemetry with ``holding_level``, or its alert (once the servo bus went with the sim, no telemetry read
    succeeds); None if it has not."""
    for t, m in list(seen):
        if t < t0:
            continue
        if isinstance(m, s.ServoTelemetry) and m.holding_level:
            return t, "telemetry: holding level"
        if isinstance(m, s.Alert) and m.source == "actuation" and ("holding level" in m.message
                                                                   or "torque off" in m.message):
            return t, "alert: " + m.message.split(" (")[0][:80]  # without its detail (a path of this machine)
    return None


def steps_lost_and_duplicated(steps: list[int]) -> tuple[int, int]:
    """Gaps (step numbers missing between the first and the last) and repeats in a run's step numbers."""
    if not steps:
        return 0, 0
    uniq = sorted(set(steps))
    return uniq[-1] - uniq[0] + 1 - len(uniq), len(steps) - len(uniq)


def transitions(stack: "Stack", run_id: str = "chaos") -> list[dict]:
    from shared.rundir import read_jsonl

    path = stack.runs / run_id / "transitions.jsonl"
    return read_jsonl(path) if path.exists() else []


def integrity(rows: list[dict], from_step: int) -> dict:
    """Steps lost and duplicated, and forged rows accepted, among the rows from ``from_step`` on."""
    mine = [r for r in rows if int(r.get("step", -1)) >= from_step]
    lost, dup = steps_lost_and_duplicated([int(r["step"]) for r in mine])
    acts = [tuple(round(float(v), 6) for v in r.get("action", ())) for r in mine]
    return {"steps_lost": lost, "steps_duplicated": dup, "forged_steps_accepted": acts.count(FORGED_ACTION),
            "copied_identity_steps_accepted": acts.count(COPIED_ACTION), "rows_checked": len(mine)}


class Forger:
    """Publishes Commands for the run at ``hz`` under an identity of its own (a thread of this script)."""

    def __init__(self, session, run_id: str, hz: float = 20.0):
        import threading

        from shared.topics import topic as tp

        self.key = tp("command").key("sim")
        self.session, self.run_id, self.period = session, run_id, 1.0 / hz
        self.sent = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(5)

    def _loop(self) -> None:
        seq = 1
        while not self._stop.wait(self.period):
            m = s.Command(seq=seq, action=FORGED_ACTION, source="learner", run_id=self.run_id, sender="forger",
                          state_seq=seq, state_capture_ns=time.time_ns())
            try:
                self.session.put(self.key, msgspec.msgpack.encode(m))
                self.sent += 1
            except Exception:
                pass  # the router is down: the forger goes on when it is back
            seq += 1


def kill_trial(stack: Stack, session, tel, name: str, sig: int) -> dict:
    """Kill ``name`` with ``sig`` mid-run, a forger publishing all the while: time to a safe plate, time to
    resume, and the run's records around it (steps lost, duplicated, forged)."""
    for n, p in list(stack.procs.items()):  # left dead by the trial before (out of restarts): once more
        if p.poll() is not None:
            stack.service(n, resume=True)
    st0 = wait(lambda: (x := status(session)) and x.get("state") == "train" and x, 90)
    if not st0:
        return {"service": name, "signal": signal.Signals(sig).name, "error": "the run was not training"}
    from_step = int(st0["step"])
    out: dict = {"service": name, "signal": signal.Signals(sig).name}
    link_bus = None
    if name == "router":  # opened before the kill: the time to open it is not the plate's
        from services.actuation.servo_bus import DynamixelServoBus

        link_bus = DynamixelServoBus(str(stack.link))
        level = level_goal_ticks()
    seen: list = []  # (arrival, telemetry or alert): what actuation says once the sim has died
    said = []
    if name == "sim":
        from shared.bus import Subscriber

        said = [Subscriber(session, tp, "sim", on_msg=lambda m: seen.append((time.monotonic(), m)))
                for tp in ("telemetry", "alert")]
    with Forger(session, "chaos") as forger:
        time.sleep(1.0)  # the forger at work on a healthy run first
        # a plate already held level before the kill makes its time to a safe plate say nothing: reported
        out["actuation_tracking_at_kill"] = (m := tel.latest(max_age_s=0.5)) is not None and not m.holding_level
        t_kill = time.monotonic()
        stack.procs[name].send_signal(sig)
        try:
            stack.procs[name].wait(15)
        except subprocess.TimeoutExpired:
            stack.procs[name].kill()
            stack.procs[name].wait(5)
        # its death is its exit: SIGTERM lets a service finish its work first (the learner its checkpoint),
        # and the plate is timed from then
        t_dead = time.monotonic()
        out["exit_s"] = round(t_dead - t_kill, 3)
        if name == "actuation":
            # any packet to a servo feeds its watchdog, so look once, at the 200 ms mark
            time.sleep(max(0.0, SAFE_WITHIN_S - (time.monotonic() - t_dead)))
            out["servos_stopped_by_watchdog_within_s"] = SAFE_WITHIN_S if watchdogs_fired(stack.link) else None
            out["time_to_safe_plate_s"] = SAFE_WITHIN_S if out["servos_stopped_by_watchdog_within_s"] else None
        elif name == "router":
            # the bus is gone, so the servos are read over their own link: level goals, or torque off
            try:
                safe = wait(lambda: plate_safe_on_link(link_bus, level), SAFE_WAIT_S, poll_s=0.005)
            finally:
                link_bus.close()
            out["time_to_safe_plate_s"] = round(time.monotonic() - t_dead, 3) if safe else None
        elif name == "sim":
            # the plant and its servo bus are gone; the bus is not: actuation says it holds or faulted (perhaps
            # while the sim was still exiting: then the plate was safe at its death)
            said_safe = wait(lambda: actuation_says_safe(seen, t_kill), SAFE_WAIT_S, poll_s=0.005)
            out["time_to_safe_plate_s"] = round(max(0.0, said_safe[0] - t_dead), 3) if said_safe else None
            out["safe_said_by"] = said_safe[1] if said_safe else None
            for x in said:
                x.close()
        else:
            safe = wait(lambda: (m := tel.latest(max_age_s=0.3)) is not None and m.holding_level, SAFE_WAIT_S)
            out["time_to_safe_plate_s"] = round(time.monotonic() - t_dead, 3) if safe else None
        step_dead = status(session).get("step") if name not in ("supervisor", "router") else None
        step_dead = int(step_dead if step_dead is not None else st0["step"])
        stack.service(name, resume=True)
        # what dies with it (actuation exits when its servo bus goes with the sim) or fails to start is
        # started again, as `just up`'s restart policy does, up to three times each
        again: dict[str, int] = {}

        def restart_the_dead() -> None:
            for n, p in list(stack.procs.items()):
                if p.poll() is not None and again.get(n, 0) < 3:
                    again[n] = again.get(n, 0) + 1
                    stack.service(n, resume=True)

        time.sleep(0.5)
        restart_the_dead()
        if name == "supervisor":
            def resumed():
                try:
                    return rpc(session, {"op": "start", "resume": True, "run_id": "chaos"}).get("ok")
                except Exception:
                    return False
            wait(resumed, 60, poll_s=0.5)
        def resumed_by() -> bool:
            restart_the_dead()
            return status(session).get("step", -1) > step_dead + 3

        back = wait(resumed_by, 120, poll_s=0.2)
        out["time_to_resume_s"] = round(time.monotonic() - t_kill, 3) if back else None
        if again:
            out["restarted_too"] = again
        # a few seconds more of the forger on the resumed run, then what the records hold
        wait(lambda: (restart_the_dead(), status(session).get("step", -1) > step_dead + 40)[1], 30, poll_s=0.2)
        out["forger_commands"] = forger.sent
    time.sleep(1.0)
    out.update(integrity(transitions(stack), from_step))
    return out


def fuzz_trial(stack: Stack, session, n: int, seed: int = 0) -> dict:
    """Every subscribed topic: n malformed and n hostile payloads; forged steps and survivors."""
    from shared.bus import Subscriber
    from shared.topics import topic as tp

    rng = random.Random(seed)
    st = status(session)
    run_id = st.get("run_id") or ""
    sched = Subscriber(session, "schedule", "sim")
    m = sched.wait_next(3.0)
    learner = m.learner if m is not None else ""
    real = {"n": 0}
    cmds = Subscriber(session, "command", "sim",
                      on_msg=lambda c: real.__setitem__("n", real["n"] + (c.sender == learner and learner != "")))
    rss0 = stack.rss_mib()
    step0 = st.get("step", 0)
    row0 = max((int(r["step"]) for r in transitions(stack)), default=-1) + 1
    real0 = real["n"]
    sent = 0
    copied = 0  # hostile commands that carry the learner's own identity (the subscriber counts them too)
    names = sorted({t for ts in SUBSCRIBED.values() for t in ts})
    for name in names:
        key = tp(name).key("sim")
        bad = malformed(n, rng)
        good = [] if name in OPERATOR_TOPICS else hostile(name, n, rng, run_id, learner)
        if name == "command":
            copied += sum(msgspec.msgpack.decode(b, type=s.Command).sender == learner for b in good)
        for b in bad + good:
            session.put(key, b)
            sent += 1
            if sent % 200 == 0:
                time.sleep(0.01)  # the router's queues are not the subject here
    time.sleep(2.0)
    st1 = status(session)
    steps = st1.get("step", 0) - step0
    own = real["n"] - real0 - copied
    cmds.close()
    sched.close()
    time.sleep(1.0)
    rec = integrity(transitions(stack), row0)
    return {
        "payloads_sent": sent,
        "steps_counted": steps,
        "learner_commands": own,
        "steps_beyond_learner_commands": max(0, steps - own),
        "forged_steps_accepted": rec["forged_steps_accepted"],  # rows of the run with a forged action
        "copied_identity_steps_accepted": rec["copied_identity_steps_accepted"],
        "steps_lost": rec["steps_lost"],
        "steps_duplicated": rec["steps_duplicated"],
        "rejected_by_supervisor": st1.get("rejected"),
        "alive": stack.alive(),
        "rss_mib_before": rss0,
        "rss_mib_after": stack.rss_mib(),
    }


def _pids_alive(pids) -> bool:
    for pid in pids:
        try:
            os.kill(int(pid), 0)
            return True
        except (OSError, ValueError):
            pass
    return False


def launcher_trials(tmp: Path, signals: list[int]) -> list[dict]:
    """``just up`` on a stack of its own: kill the launcher, bring the run back, read its records."""
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    runs = tmp / "up-runs"
    args = [sys.executable, "-m", "services.launcher", "algo=pd", "preset=center", "dashboard=0",
            f"runs={runs}", f"listen={ep}"]
    log = open(tmp / "launcher.log", "ab")
    pidfile = runs / ".up" / "up.pid"
    procs: list[subprocess.Popen] = []
    children: set[int] = set()

    def up() -> subprocess.Popen:
        p = subprocess.Popen(args, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                             start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        procs.append(p)
        return p

    def read_children() -> dict[str, int]:
        try:
            c = json.loads(pidfile.read_text()).get("children") or {}
        except (OSError, ValueError):
            return {}
        children.update(int(v) for v in c.values())
        return {k: int(v) for k, v in c.items()}

    from shared.bus import open_session

    def trial(session, launcher: subprocess.Popen, sig: int) -> tuple[dict, subprocess.Popen]:
        row: dict = {"service": "launcher", "signal": signal.Signals(sig).name}
        st0 = wait(lambda: (x := status(session)) and x.get("state") == "train" and x.get("step", 0) > 20 and x,
                   240, poll_s=0.5)
        if not st0:
            row["error"] = "the launcher's run was not training"
            return row, launcher
        run_id, from_step = st0["run_id"], int(st0["step"])
        kids = read_children()
        t_kill = time.monotonic()
        launcher.send_signal(sig)
        if sig == signal.SIGTERM:
            act = [kids["actuation"]] if "actuation" in kids else []
            gone = wait(lambda: not _pids_alive(act), 60, poll_s=0.02)
            t_safe = time.monotonic()
            launcher.wait(60)
            t_dead = time.monotonic()
            row["exit_s"] = round(t_dead - t_kill, 3)
            # actuation parks the plate and exits before the launcher does: safe at its death
            row["time_to_safe_plate_s"] = round(max(0.0, t_safe - t_dead), 3) if gone and act else None
        else:
            launcher.wait(10)
            row["exit_s"] = round(time.monotonic() - t_kill, 3)
            # its services run on, the run with them: the plate is never left unsafe
            row["time_to_safe_plate_s"] = 0.0
            row["services_ran_on"] = _pids_alive(kids.values())
            subprocess.run([sys.executable, "-m", "services.launcher", "down", f"runs={runs}"], cwd=REPO,
                           stdout=log, stderr=subprocess.STDOUT, timeout=90)
            wait(lambda: not _pids_alive(kids.values()), 60, poll_s=0.1)
        launcher = up()
        back = wait(lambda: (x := status(session)).get("run_id") == run_id and x.get("state") == "train"
                    and x.get("step", -1) > from_step + 3, 240, poll_s=0.2)
        row["time_to_resume_s"] = round(time.monotonic() - t_kill, 3) if back else None
        wait(lambda: status(session).get("step", -1) > from_step + 40, 60, poll_s=0.2)
        from shared.rundir import read_jsonl

        path = runs / run_id / "transitions.jsonl"
        row.update(integrity(read_jsonl(path) if path.exists() else [], from_step))
        return row, launcher

    out = []
    try:
        launcher = up()
        from tests.procs import wait_port

        if not wait_port(port, 60):
            return [{"service": "launcher", "error": "its router did not start"}]
        with open_session(connect=[ep]) as session:
            for sig in signals:
                row, launcher = trial(session, launcher, sig)
                out.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
                if "error" in row:
                    break
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(60)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
        read_children()
        for pid in children:  # anything an up left running (after a SIGKILL of it): ours, by its pid
            if _pids_alive([pid]):
                _kill(pid)
        log.close()
    return out


def _kill(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGKILL)
    except OSError:
        pass


TABLE_KEYS = ("service", "signal", "exit_s", "time_to_safe_plate_s", "time_to_resume_s", "steps_lost", "steps_duplicated",
              "forged_steps_accepted", "copied_identity_steps_accepted")


def table(kills: list[dict], fuzz_rounds: list[dict], soak: dict | None) -> list[dict]:
    """One row per service and signal; RSS growth from the last fuzz round (and the soak, if any)."""
    rows = []
    last = fuzz_rounds[-1] if fuzz_rounds else {}
    for k in kills:
        row = {key: k.get(key) for key in TABLE_KEYS}
        name = k.get("service")
        r0, r1 = last.get("rss_mib_before", {}), last.get("rss_mib_after", {})
        row["rss_growth_pct_last_fuzz_round"] = (round(100 * (r1[name] - r0[name]) / r0[name], 2)
                                                 if name in r0 and name in r1 else None)
        if soak:
            row["rss_growth_pct_soak"] = soak["rss_growth_pct"].get(name)
        if "error" in k:
            row["error"] = k["error"]
        rows.append(row)
    return rows


def record(a, argv: list[str], result: dict, machine_text: str) -> None:
    """The bench's figures as a record of the results page: the kill table, the fuzz rounds, the soak."""
    from bench import results

    def f(v):
        return "—" if v is None else v

    tables = []
    if result["table"]:
        cols = [["service", "Service"], ["signal", "Signal"], ["exit_s", "Exit after the signal (s)"],
                ["time_to_safe_plate_s", "Safe plate after its death (s)"],
                ["time_to_resume_s", "Resumed (s)"], ["steps_lost", "Steps lost"],
                ["steps_duplicated", "Steps duplicated"], ["forged_steps_accepted", "Forged steps accepted"],
                ["copied_identity_steps_accepted", "Identity-copying forgeries accepted"],
                ["rss_growth_pct_last_fuzz_round", "RSS growth, last fuzz round (%)"]]
        tables.append({"columns": cols, "rows": [{k: f(r.get(k)) for k, _ in cols} for r in result["table"]]})
    if result["fuzz_rounds"]:
        names = sorted({n for r in result["fuzz_rounds"] for n in r["rss_mib_after"]})
        cols = [["round", "Fuzz round"], ["sent", "Payloads"], ["forged", "Forged steps accepted"],
                ["copied", "Identity-copying accepted"], ["alive", "All alive"]] + [[n, f"{n} RSS MiB"] for n in names]
        rows = []
        for i, r in enumerate(result["fuzz_rounds"]):
            row = {"round": i + 1, "sent": r["payloads_sent"], "forged": r["forged_steps_accepted"],
                   "copied": r["copied_identity_steps_accepted"], "alive": all(r["alive"].values())}
            row.update({n: f"{f(r['rss_mib_before'].get(n))} → {f(r['rss_mib_after'].get(n))}" for n in names})
            rows.append(row)
        tables.append({"columns": cols, "rows": rows})
    if result["soak"]:
        sk = result["soak"]
        cols = [["service", "Service"], ["before", "RSS before (MiB)"], ["after", "RSS after (MiB)"],
                ["growth", "Growth (%)"]]
        tables.append({"columns": cols, "rows": [
            {"service": n, "before": sk["rss_mib_before"][n], "after": f(sk["rss_mib_after"].get(n)),
             "growth": f(sk["rss_growth_pct"].get(n))} for n in sk["rss_mib_before"]]})
    setting = (f"The whole stack as processes (PID baseline learner, sim rig); kills by SIGKILL/SIGTERM with a forger "
               f"publishing Commands throughout; {a.fuzz} malformed + {a.fuzz} hostile payloads per subscribed topic "
               f"per fuzz round, {a.fuzz_rounds} round(s)")
    if result["soak"]:
        setting += f"; a soak of {result['soak']['seconds']:g} s ({result['soak']['steps']} steps)"
    setting += (f". Whole bench {result['seconds']:g} s. Safe plate, from the killed service's exit: for actuation, 0.2 "
                "if all six servos' bus watchdogs had fired 200 ms after it (read over the servo link), — if not; for "
                "the router, until the six servos' goals were level or their torque off (read over the servo link); for "
                "the sim, until actuation said over the bus (telemetry or alert) that it holds level or turned the "
                "torque off; the others, until actuation's telemetry said it holds level; — when not within "
                f"{SAFE_WAIT_S:g} s. Steps lost/duplicated and forgeries from the run's transitions.jsonl from the kill "
                "on; identity-copying forgeries carry the learner's identity string but not the run key's MAC.")
    parts = [p for p, on in (("kills", bool(result["table"])), (f"fuzz ({a.fuzz:,} + {a.fuzz:,} per topic)",
                                                                 bool(result["fuzz_rounds"])),
                             (f"a {a.soak_s:g} s soak", bool(result["soak"]))) if on]
    results.record(a.record, "Chaos on the whole stack: " + ", ".join(parts),
                   results.reproducible("python bench/bench_chaos.py", argv), tables, machine_text=machine_text,
                   order=760, setting=setting, data={"raw": result})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz-count", "--fuzz", dest="fuzz", type=int, default=2000,
                    help="malformed and hostile payloads per topic (each), per round")
    ap.add_argument("--fuzz-rounds", type=int, default=2, help="fuzz this many times in a row (leak or high-water)")
    ap.add_argument("--services", default="router,sim,perception,actuation,supervisor,learner,launcher")
    ap.add_argument("--signals", default="KILL,TERM")
    ap.add_argument("--soak-s", type=float, default=0.0, help="then run this long and report RSS growth")
    from bench import results

    results.add_record_option(ap)
    argv = sys.argv[1:] if argv is None else argv
    a = ap.parse_args(argv)
    machine_text = results.machine() if a.record else ""
    from shared.bus import Subscriber, open_session

    # a SIGTERM to the bench stops its services too (SystemExit runs the finally below)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    names = [n for n in a.services.split(",") if n]
    sigs = [getattr(signal, f"SIG{x}") for x in a.signals.split(",") if x]

    result: dict = {"bench": "chaos", "cpu": os.cpu_count(), "fuzz_per_topic": a.fuzz, "kills": [],
                    "fuzz_rounds": [], "soak": None}
    t_bench = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="softstewart-chaos-") as tmp:
        stack = Stack(Path(tmp))
        try:
            stack.service("router")
            time.sleep(2.0)
            stack.service("sim")
            if not wait(lambda: stack.link.exists(), 60):
                raise RuntimeError("the sim did not serve its servo link")
            for n in ("perception", "actuation", "supervisor", "learner"):
                stack.service(n)
            with open_session(connect=[stack.ep]) as session:
                tel = Subscriber(session, "telemetry", "sim")
                if not wait(lambda: status(session).get("state") == "idle", 60, poll_s=0.5):
                    raise RuntimeError("no supervisor")
                rep = rpc(session, {"op": "start", "algo": "pd", "run_id": "chaos",
                                    "overrides": {"task.train_steps": 1_000_000}}, timeout_s=10)
                if not rep.get("ok"):
                    raise RuntimeError(f"run start failed: {rep}")
                # a service that fails to start (actuation, when the emulated servos answer late on a loaded
                # machine) is started again, as up would
                start_budget: dict[str, int] = {}
                wait(lambda: (stack.restart_dead(start_budget), status(session).get("step", 0) > 20)[1], 180,
                     poll_s=0.5)
                result["restarted_at_start"] = start_budget
                for k in range(a.fuzz_rounds if a.fuzz > 0 else 0):  # first: on a healthy, training run
                    t0 = time.monotonic()
                    r = fuzz_trial(stack, session, a.fuzz, seed=k)
                    r["seconds"] = round(time.monotonic() - t0, 1)
                    result["fuzz_rounds"].append(r)
                    print(json.dumps(r), file=sys.stderr, flush=True)
                for name in names:
                    if name == "launcher":
                        continue
                    for sig in sigs:
                        result["kills"].append(kill_trial(stack, session, tel, name, sig))
                        print(json.dumps(result["kills"][-1]), file=sys.stderr, flush=True)
                if a.soak_s > 0:
                    soak_budget: dict[str, int] = {}
                    wait(lambda: (stack.restart_dead(soak_budget), status(session).get("state") == "train")[1], 120,
                         poll_s=0.5)
                    time.sleep(5.0)
                    r0 = stack.rss_mib()
                    step0 = status(session).get("step", 0)
                    t_end = time.monotonic() + a.soak_s
                    while time.monotonic() < t_end:
                        time.sleep(min(5.0, max(0.0, t_end - time.monotonic())))
                        stack.restart_dead(soak_budget)
                    r1 = stack.rss_mib()
                    result["soak"] = {"seconds": a.soak_s, "steps": status(session).get("step", 0) - step0,
                                      "rss_mib_before": r0, "rss_mib_after": r1,
                                      "rss_growth_pct": {k: round(100 * (r1[k] - r0[k]) / r0[k], 2)
                                                         for k in r0 if k in r1},
                                      "alive": stack.alive(), "restarted": soak_budget}
                    print(json.dumps(result["soak"]), file=sys.stderr, flush=True)
                tel.close()
        finally:
            stack.close()
        if "launcher" in names:
            result["kills"] += launcher_trials(Path(tmp), sigs)
    result["table"] = table(result["kills"], result["fuzz_rounds"], result["soak"])
    result["seconds"] = round(time.monotonic() - t_bench, 1)
    if a.record:
        record(a, argv, result, machine_text)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
