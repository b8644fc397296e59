"""The lab profile on a real stack: a stranger on the network cannot move the plate or stop the run.

Router, sim (emulated servos), actuation and supervisor run as separate
processes, each with the generated profile (SOFTSTEWART_ZENOH_CONFIG=DIR) and
so its own identity. Then, while the test watches the sim's ground truth:
sessions without credentials or with a wrong password are refused; an
authenticated identity that may not command (perception, cli) publishes tilt
commands, faults and a forged state and calls the supervisor's stop, and nothing happens; the
teleop identity tilts the plate and the CLI stops the run. Each attempt and what
it got is printed (run with -s to see the table).
"""

from __future__ import annotations

import json
import math
import threading
import time

import pytest

from services.router.profile import write_profile
from shared import schemas
from shared.bus import BusError, Publisher, Subscriber, open_session, request
from shared.topics import query_key
from tests.procs import free_port, run_cli, wait_port

pytestmark = [pytest.mark.timeout(240)]


def _tilt(truth) -> float:
    return math.hypot(truth.plate_rpy_rad[0], truth.plate_rpy_rad[1])


class Truth:
    def __init__(self, session):
        self.lock = threading.Lock()
        self.log: list[tuple[float, float]] = []
        self.sub = Subscriber(session, "truth", "sim", on_msg=self._add)

    def _add(self, m):
        with self.lock:
            self.log.append((time.monotonic(), _tilt(m)))

    def max_tilt(self, since: float) -> float:
        with self.lock:
            return max((a for t, a in self.log if t >= since), default=math.nan)


def _command_burst(session, seconds=1.5, action=(0.9, 0.0)) -> None:
    pub = Publisher(session, "command", "sim")
    time.sleep(0.3)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pub.put(schemas.Command(action=action, source="test"))
        time.sleep(0.05)
    pub.close()


def test_only_the_profiles_identities_may_command_and_the_authenticated_stack_runs(procs, tmp_path):
    prof = tmp_path / "lab"
    write_profile(prof)
    env = {"SOFTSTEWART_ZENOH_CONFIG": str(prof)}
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    link = tmp_path / "ttyDXL"
    router = procs.start("router", "--listen", ep, env=env, name="router")
    assert wait_port(port, 15), router.output()
    sim = procs.start("sim", "serve", "--no-camera", "--servo-link", str(link), "--connect", ep,
                      "--set", 'sim.plant="nominal"', env=env, name="sim")  # a plate that rests level
    sim.wait_for_path(link, 30)
    act = procs.start("actuation", "--port", str(link), "--connect", ep, "-v", env=env, name="actuation")
    procs.start("supervisor", "--connect", ep, "--runs-dir", str(tmp_path / "runs"), env=env, name="supervisor")

    attempts: list[tuple[str, str]] = []
    watcher = open_session(connect=[ep], zenoh_config=prof, identity="cli")
    try:
        truth = Truth(watcher)
        seen = {"command": [], "fault": [], "state": []}
        subs = [Subscriber(watcher, n, "sim", on_msg=seen[n].append) for n in seen]
        deadline = time.monotonic() + 40
        tele = Subscriber(watcher, "telemetry", "sim")
        while time.monotonic() < deadline and not (tele.latest() and tele.latest().torque_on):
            time.sleep(0.1)
        assert tele.latest() is not None and tele.latest().torque_on, act.output()

        # the CLI's identity starts a run (no learner here: it waits, paused)
        p = run_cli("run", "start", "--algo", "pd", "--run-id", "lab1", "--connect", ep, "--json", env=env)
        assert p.returncode == 0, p.stderr
        attempts.append(("cli: run start", json.loads(p.stdout)["state"]))

        # 1. no credentials at all, and a wrong password: refused at connection
        for label, kw in (
            ("no credentials", {"zenoh_config": None}),
            ("wrong password", {"zenoh_config": _wrong_password(tmp_path, prof)}),
        ):
            with pytest.raises(BusError, match="cannot reach") as e:
                open_session(connect=[ep], identity="teleop", **kw)
            attempts.append((label + ": open session", str(e.value).split(" (zenoh")[0]))
        p = run_cli("run", "stop", "--connect", ep)
        assert p.returncode == 2
        attempts.append(("no credentials: softstewart run stop", f"exit {p.returncode}"))

        # 2. authenticated, but not allowed: commands, faults and the supervisor's stop are dropped
        for ident in ("perception", "cli"):
            with open_session(connect=[ep], zenoh_config=prof, identity=ident) as s:
                t0 = time.monotonic()
                _command_burst(s)
                tilt = truth.max_tilt(t0)
                assert tilt < math.radians(0.5), f"{ident}'s commands moved the plate ({math.degrees(tilt):.2f}°)"
                attempts.append((f"{ident}: 1.5 s of tilt commands", f"plate at most {math.degrees(tilt):.2f}°"))
                fpub = Publisher(s, "fault", "sim")
                time.sleep(0.3)
                fpub.put(schemas.Fault(kind="buckle"))
                time.sleep(0.5)
                attempts.append((f"{ident}: publish fault buckle", f"{len(seen['fault'])} delivered"))
                fpub.close()
                if ident == "cli":  # a forged puck state steers the learner as surely as a command
                    spub = Publisher(s, "state", "sim")
                    time.sleep(0.3)
                    spub.put(schemas.State(puck_xy_m=(0.1, 0.1), puck_valid=True, plate_valid=True))
                    time.sleep(0.5)
                    attempts.append(("cli: publish a forged state", f"{len(seen['state'])} delivered"))
                    spub.close()
                if ident == "perception":
                    try:
                        rep = request(s, query_key("sim"), {"op": "stop"}, timeout_s=2.0)
                        got = f"answered {rep}"
                    except BusError as e:
                        got = str(e).split(":")[-1].strip()
                    attempts.append(("perception: supervisor stop", got))
        assert seen["command"] == [] and seen["fault"] == [] and seen["state"] == [], seen
        p = run_cli("run", "status", "--connect", ep, "--json", env=env)
        assert p.returncode == 0 and json.loads(p.stdout)["state"] == "paused", p.stdout + p.stderr

        # 3. the identities that may: teleop tilts the plate, the CLI stops the run
        with open_session(connect=[ep], zenoh_config=prof, identity="teleop") as s:
            t0 = time.monotonic()
            _command_burst(s)
            tilt = truth.max_tilt(t0)
        assert tilt > math.radians(2.0), f"teleop's commands did not tilt the plate ({math.degrees(tilt):.2f}°)"
        attempts.append(("teleop: 1.5 s of tilt commands", f"plate tilted to {math.degrees(tilt):.2f}°"))
        assert len(seen["command"]) > 10
        p = run_cli("run", "stop", "--connect", ep, "--json", env=env)
        assert p.returncode == 0 and json.loads(p.stdout)["state"] == "stopped", p.stderr
        attempts.append(("cli: run stop", json.loads(p.stdout)["state"]))
        for sub in [*subs, tele, truth.sub]:
            sub.close()
    finally:
        watcher.close()
        print("\nattempt | what it got")
        for what, got in attempts:
            print(f"{what} | {got}")


def _wrong_password(tmp_path, prof):
    text = (prof / "teleop.json5").read_text()
    start = text.index('"password": "') + len('"password": "')
    bad = tmp_path / "teleop-wrong.json5"
    bad.write_text(text[:start] + "not-the-password" + text[text.index('"', start) :])
    return bad
