"""Chaos on the whole stack: kill each service mid-run, fuzz every topic, and see what survives.

    .venv/bin/python bench/bench_chaos.py [--fuzz 2000] [--services actuation,learner,perception,supervisor]

Starts a router, ``sim serve`` (rendering frames), perception, actuation, supervisor and the
learner (the PID baseline, so that no learning time is measured) as processes, starts a run, and
then, for each service in turn and for SIGKILL and SIGTERM:

* kills it while the run trains and measures the **time to a safe plate**: for actuation, whether
  all six servos report their bus watchdog fired 200 ms after the kill (read once over the servo
  link with dynamixel-sdk, as any packet feeds the watchdog: they stopped by themselves); for the others, until actuation's telemetry says it holds the
  plate level (commands stopped or state went invalid), or the run pauses (supervisor: the
  learner holds once the Schedule goes stale, and actuation levels);
* restarts it (the learner with ``--resume``, the supervisor with ``run start --resume``) and
  measures the **time to resume** (the run's step count advancing again).

Then it fuzzes every topic a service subscribes to with ``--fuzz`` malformed payloads (random
bytes, truncated and wrong-type encodings) and ``--fuzz`` decodable-but-hostile ones (NaN and
huge values, forged run ids and identities, replayed sequence numbers), and reports the
**forged steps accepted** (steps the supervisor counted beyond the learner's own commands),
commands actuation refused, whether every service is still alive, and every service's RSS before
and after. Operator channels (``fault``, ``release``) get malformed payloads only: a decodable
fault is an order, and who may give it is the router's access control (issue "Ready for the
real rig"). Prints one JSON object. The 100,000-payload fuzz and the hour's soak of the issue
are this script with ``--fuzz 100000`` and ``--soak-s 3600``.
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
            m = s.Command(seq=seq, action=(_num(rng), _num(rng)), source=rng.choice(["learner", "teleop", ""]),
                          run_id=rng.choice([run_id, "", "forged"]), sender=rng.choice([learner, "", "outsider"]),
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


def kill_trial(stack: Stack, session, tel, name: str, sig: int) -> dict:
    """Kill ``name`` with ``sig`` mid-run: time to a safe plate, time to resume."""
    st0 = wait(lambda: (x := status(session)) and x.get("state") == "train" and x, 60)
    if not st0:
        return {"error": "the run was not training before the kill"}
    t_kill = time.monotonic()
    stack.procs[name].send_signal(sig)
    try:
        stack.procs[name].wait(15)
    except subprocess.TimeoutExpired:
        stack.procs[name].kill()
    out: dict = {"service": name, "signal": signal.Signals(sig).name}
    if name == "actuation":
        # any packet to a servo feeds its watchdog, so look once, at the 200 ms mark
        time.sleep(max(0.0, SAFE_WITHIN_S - (time.monotonic() - t_kill)))
        out["servos_stopped_by_watchdog_within_s"] = SAFE_WITHIN_S if watchdogs_fired(stack.link) else None
    else:
        safe = wait(lambda: (m := tel.latest(max_age_s=0.3)) is not None and m.holding_level, 5)
        out["time_to_safe_plate_s"] = round(time.monotonic() - t_kill, 3) if safe else None
    step_dead = status(session).get("step") if name != "supervisor" else st0["step"]
    stack.service(name, resume=True)
    if name == "supervisor":
        def resumed():
            try:
                rep = rpc(session, {"op": "start", "resume": True, "run_id": "chaos"})
                return rep.get("ok")
            except Exception:
                return False
        wait(resumed, 60, poll_s=0.5)
    back = wait(lambda: (x := status(session)).get("step", -1) > (step_dead or 0) + 3 and x, 120, poll_s=0.1)
    out["time_to_resume_s"] = round(time.monotonic() - t_kill, 3) if back else None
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
    return {
        "payloads_sent": sent,
        "steps_counted": steps,
        "learner_commands": own,
        "forged_steps_accepted": max(0, steps - own),
        "rejected_by_supervisor": st1.get("rejected"),
        "alive": stack.alive(),
        "rss_mib_before": rss0,
        "rss_mib_after": stack.rss_mib(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz", type=int, default=2000, help="malformed and hostile payloads per topic (each)")
    ap.add_argument("--services", default="actuation,learner,perception,supervisor")
    ap.add_argument("--signals", default="KILL,TERM")
    ap.add_argument("--soak-s", type=float, default=0.0, help="then run this long and report RSS growth")
    a = ap.parse_args(argv)
    from shared.bus import Subscriber, open_session

    # a SIGTERM to the bench stops its services too (SystemExit runs the finally below)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    result: dict = {"bench": "chaos", "cpu": os.cpu_count(), "fuzz_per_topic": a.fuzz, "kills": [], "fuzz": None}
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
                wait(lambda: status(session).get("step", 0) > 20, 120, poll_s=0.5)
                result["fuzz"] = fuzz_trial(stack, session, a.fuzz)  # first: on a healthy, training run
                print(json.dumps(result["fuzz"]), file=sys.stderr, flush=True)
                for name in a.services.split(","):
                    for sig in a.signals.split(","):
                        result["kills"].append(kill_trial(stack, session, tel, name, getattr(signal, f"SIG{sig}")))
                        print(json.dumps(result["kills"][-1]), file=sys.stderr, flush=True)
                if a.soak_s > 0:
                    r0 = stack.rss_mib()
                    time.sleep(a.soak_s)
                    r1 = stack.rss_mib()
                    result["soak"] = {"seconds": a.soak_s, "rss_growth_pct": {
                        k: round(100 * (r1[k] - r0[k]) / r0[k], 2) for k in r0 if k in r1}}
                tel.close()
        finally:
            stack.close()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
