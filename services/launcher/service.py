"""`just up` / `just down`: start the whole system on this machine, supervise it, stop it cleanly.

    python -m services.launcher [hw=1 port=/dev/ttyUSB0 camera=opencv:0] [algo=mppi] [preset=center] [samples=0] [run=1]
                                [config=lab.toml] [zenoh=LAB_PROFILE_DIR] [dashboard=8765] [record=1]
                                [record_frames=jpeg] [record_frame_hz=10] [side_nice=10]
    python -m services.launcher down

Simulated rig (default): router, sim serve (servos on a pseudo-terminal),
perception (sim frames), actuation (on the sim's servo link), learner,
supervisor, and the dashboard (a page on ``dashboard=PORT``, 0: none, bound to
``dashboard_host``); then a default run is started (``run=0`` skips it), and
with ``record=1`` an MCAP recording of its topics is kept in the run's
directory (``recording.mcap``) until it stops, camera frames thinned to
``record_frame_hz`` and compressed as ``record_frames``. The services outside
the control loop (dashboard, recorder) run at niceness ``side_nice``: on two
cores they take only what the control chain leaves. Lab rig
(``hw=1``): the same services without the sim, actuation on ``port``,
perception on ``camera``, and the supervisor asks the operator for puck
releases.

Every process's output goes to ``<runs>/.up/<name>.log``; the pid file
``<runs>/.up/up.pid`` lets ``down`` find this process. Ctrl-C (or ``down``)
stops the services in reverse start order, each with SIGTERM and a deadline
before SIGKILL, so actuation turns the servos' torque off on its way out. A
run ends only by ``softstewart run stop``: the supervisor records it as
interrupted, and the next ``up`` continues it (``run=1`` starts a run only
when none is unfinished).

Restart policy (declared, not hand-coded per service): a service that dies
on its own is restarted up to ``max_restarts`` times with a doubling backoff,
a budget that is whole again once the service has run ``HEALTHY_S`` without
dying; the learner is restarted with ``--resume`` on the current run, so the
run continues where it paused, and a restarted supervisor continues the run
from its records. The router is restarted like the rest, on the same
endpoint: every session reconnects to it by itself, and the run goes on. A
disk too full for the pid file is reported and retried, never a reason to
stop the rig.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from shared import rundir
from shared.config import DEFAULT_PRESET, preset_name
from shared.process import stop_process

REPO = Path(__file__).resolve().parents[2]

DEFAULTS = {
    "hw": "0",
    "port": "",
    "camera": "",
    "algo": "mppi",
    "preset": DEFAULT_PRESET,
    "task": "",
    "run": "1",
    "rig": "sim",
    "listen": "tcp/127.0.0.1:7447",
    "runs": "runs",
    "max_restarts": "3",
    "device": "",
    # K of the default run: "" sizes it to this machine's budget at start (learner.samples = 0) unless
    # a preset other than the default was asked for (its own K then); a number fixes it
    "samples": "",
    "config": "",  # the lab's TOML config (neutral ticks, calibration), given to every service
    "zenoh": "",  # a lab profile directory (softstewart lab-profile): each service its own identity
    "dashboard": "8765",
    "dashboard_host": "127.0.0.1",
    "record": "0",
    # record=1's camera frames: an hour of them at 10 Hz in JPEG is a few GB; raw at 60 Hz would be ~190 GB
    "record_frames": "jpeg",
    "record_frame_hz": "10",
    # niceness of the services outside the control loop (dashboard, recorder): on a machine with few cores
    # they get the CPU the control chain leaves, so a page or a recording does not cost it deadlines; 0: as the rest
    "side_nice": "10",
}

SIDE_SERVICES = ("dashboard", "recorder")  # not in the control loop: started at ``side_nice``


HEALTHY_S = 120.0  # a service that ran this long since its last restart gets its whole restart budget back


class UpError(RuntimeError):
    pass


def parse_args(argv: list[str]) -> tuple[str, dict[str, str]]:
    """``[down] key=value ...`` (``--key=value`` and ``--key value`` too) → (action, options)."""
    opts = dict(DEFAULTS)
    given: set[str] = set()
    action = "up"
    it = iter(argv)
    for a in it:
        if a in ("up", "down"):
            action = a
            continue
        if a in ("-h", "--help"):
            action = "help"
            continue
        key, sep, val = a.lstrip("-").partition("=")
        key = key.replace("-", "_")
        if not sep:
            if a.startswith("--"):
                val = next(it, None)
                if val is None:
                    raise UpError(f"option {a} needs a value")
            else:
                raise UpError(f"expected key=value, got {a!r}")
        if key not in DEFAULTS:
            raise UpError(f"unknown option {key!r}; known: {', '.join(DEFAULTS)}")
        opts[key] = val
        given.add(key)
    # task=arbitrary alone starts from that task's preset, as `train --task` and `run start --task` do
    opts["preset"] = preset_name(opts["preset"] if "preset" in given else None, opts["task"] or None)
    for flag in ("hw", "run", "record"):
        if opts[flag] not in ("0", "1", "true", "false", "yes", "no"):
            raise UpError(f"{flag} must be 0 or 1, got {opts[flag]!r}")
    if truthy(opts["hw"]) and not opts["port"]:
        raise UpError("hw=1 needs port=/dev/ttyUSB0 (the servo bus)")
    try:
        if int(opts["max_restarts"]) < 0:
            raise ValueError
    except ValueError:
        raise UpError("max_restarts must be an integer >= 0") from None
    if opts["record_frames"] not in ("raw", "png", "jpeg"):
        raise UpError(f"record_frames must be raw, png or jpeg, got {opts['record_frames']!r}")
    try:
        if float(opts["record_frame_hz"]) < 0:
            raise ValueError
    except ValueError:
        raise UpError(f"record_frame_hz must be a rate >= 0 (0: every frame), got {opts['record_frame_hz']!r}") from None
    if not opts["side_nice"].isdigit() or int(opts["side_nice"]) > 19:
        raise UpError(f"side_nice must be a niceness in 0..19, got {opts['side_nice']!r}")
    if not opts["dashboard"].isdigit() or int(opts["dashboard"]) > 65535:
        raise UpError(f"dashboard must be a port number (0: no dashboard), got {opts['dashboard']!r}")
    if opts["samples"] == "" and "preset" not in given:
        opts["samples"] = "0"
    if opts["samples"] and not opts["samples"].isdigit():
        raise UpError(f"samples must be a number of samples (0: sized to this machine), got {opts['samples']!r}")
    if truthy(opts["record"]) and not truthy(opts["run"]):
        raise UpError("record=1 keeps a recording of the run: it needs run=1")
    return action, opts


def truthy(v: str) -> bool:
    return v in ("1", "true", "yes")


def connect_of(listen: str) -> str:
    """Where clients connect for a router listening on ``listen`` (0.0.0.0 → loopback)."""
    return listen.replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")


@dataclass
class Service:
    name: str
    args: list[str]
    proc: subprocess.Popen | None = None
    log: Path | None = None
    restarts: int = 0
    next_restart_at: float = 0.0
    history: list[float] = field(default_factory=list)
    nice: int = 0  # niceness to start it at (the `nice` command execs it: its pid is the service's)

    def command(self, extra: list[str] | None = None) -> list[str]:
        cmd = [sys.executable, "-m", "services.cli", *self.args, *(extra or [])]
        if self.nice > 0 and shutil.which("nice"):
            cmd = ["nice", "-n", str(self.nice), *cmd]
        return cmd

    def start(self, logs: Path, extra: list[str] | None = None) -> None:
        self.log = logs / f"{self.name}.log"
        f = open(self.log, "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            self.command(extra),
            cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
            start_new_session=True,  # Ctrl-C reaches up.py only; it stops the children in order
        )
        f.close()
        self.history.append(time.monotonic())

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def note_healthy(self, now: float, healthy_s: float = HEALTHY_S) -> bool:
        """A service alive for ``healthy_s`` since its last start has its restarts forgiven; True if they were."""
        if self.restarts and self.history and now - self.history[-1] >= healthy_s:
            self.restarts = 0
            self.next_restart_at = 0.0
            return True
        return False

    def stop(self, timeout_s: float = 10.0) -> int | None:
        return None if self.proc is None else stop_process(self.proc, timeout_s)


def plan_services(o: dict[str, str], link: Path) -> list[Service]:
    hw = truthy(o["hw"])
    c = ["--connect", connect_of(o["listen"])]
    rig = ["--rig", o["rig"]]
    if o.get("config"):  # every service but the router reads the config: pass it along with the rig name
        rig += ["--config", str(Path(o["config"]).expanduser().resolve())]
    runs_set = ["--set", f'supervisor.runs_dir="{o["runs"]}"']
    out = [Service("router", ["router", "--listen", o["listen"]])]
    if not hw:
        out.append(Service("sim", ["sim", "serve", "--servo-link", str(link), "--preset", o["preset"], *c, *rig]))
    perc = ["perception", "--preset", o["preset"], *c, *rig]
    if o["camera"]:
        perc += ["--source", o["camera"]]
    if hw:  # its camera's frames onto the bus, as the sim's are: for the dashboard and record=1
        perc += ["--publish-frames", "1"]
    out.append(Service("perception", perc))
    act = ["actuation", "--port", o["port"] if hw else str(link), "--preset", o["preset"], *c, *rig]
    if not hw:
        act.append("--sim-clock")  # the learner follows the sim clock; so must the command watchdog
    out.append(Service("actuation", act))
    learner = ["learner", *c, *rig, *runs_set]
    if o["device"]:
        learner += ["--device", o["device"]]
    out.append(Service("learner", learner))
    sup = ["supervisor", "--preset", o["preset"], *c, *rig, "--runs-dir", o["runs"]]
    if hw:
        sup += ["--lab", "--set", 'supervisor.watched=["perception", "actuation", "learner"]']
    out.append(Service("supervisor", sup))
    if int(o["dashboard"]):
        out.append(Service("dashboard", ["dashboard", "--port", o["dashboard"], "--host", o["dashboard_host"],
                                         "--preset", o["preset"], *c, *rig]))
    for svc in out:
        if svc.name in SIDE_SERVICES:
            svc.nice = int(o.get("side_nice") or 0)
    return out


def recorder_service(o: dict[str, str], run_dir: str) -> Service:
    """The recorder of one run: every topic into ``<run dir>/recording.mcap`` (a restart writes the next name)."""
    rig = ["--rig", o["rig"]] + (["--config", str(Path(o["config"]).expanduser().resolve())] if o.get("config") else [])
    return Service("recorder", ["record", "-o", str(Path(run_dir) / "recording.mcap"),
                                "--frames", o["record_frames"], "--frame-hz", o["record_frame_hz"],
                                "--connect", connect_of(o["listen"]), *rig], nice=int(o.get("side_nice") or 0))


class Up:
    def __init__(self, o: dict[str, str]):
        self.o = o
        self.runs = Path(o["runs"])
        self.dir = self.runs / ".up"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.pidfile = self.dir / "up.pid"
        self.link = self.dir / "ttyDXL"
        if o.get("zenoh"):  # the children inherit it; each picks its own identity's file
            from shared.bus import ENV_ZENOH_CONFIG

            os.environ[ENV_ZENOH_CONFIG] = str(Path(o["zenoh"]).expanduser().resolve())
        self.services = plan_services(o, self.link)
        self.stopping = False
        self.run_id: str | None = None
        self.session = None
        self._continue_at: float | None = None
        self._pidfile_due = False  # the last pid-file write failed (a full disk): write it again

    def _check_not_running(self) -> None:
        if self.pidfile.exists():
            try:
                pid = json.loads(self.pidfile.read_text())["pid"]
                os.kill(pid, 0)
            except (ProcessLookupError, ValueError, KeyError, json.JSONDecodeError):
                return  # stale
            raise UpError(f"`just up` is already running (pid {pid}); `just down` stops it")

    def _write_pidfile(self) -> None:
        data = {"pid": os.getpid(), "children": {s.name: s.proc.pid for s in self.services if s.proc}}
        try:
            rundir.atomic_write(self.pidfile, json.dumps(data))
        except OSError as e:
            # a full disk must not take the rig down: the services run on; `down` may find an older pid file
            if not self._pidfile_due:
                print(f"[up] cannot write {self.pidfile} ({e.strerror or e}); retrying every few seconds "
                      "(until then `just down` may not see the newest children)", flush=True)
            self._pidfile_due = True
            return
        if self._pidfile_due:
            print(f"[up] {self.pidfile} written again", flush=True)
        self._pidfile_due = False

    def _wait_router(self, timeout_s: float = 30) -> None:
        import socket

        ep = connect_of(self.o["listen"])
        host, _, port = ep.split("/", 1)[1].rpartition(":")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with socket.socket() as sk:
                sk.settimeout(0.3)
                if sk.connect_ex((host.strip("[]"), int(port))) == 0:
                    return
            if not self.services[0].alive():
                raise UpError(f"the router exited; see {self.services[0].log}")
            time.sleep(0.1)
        raise UpError(f"the router did not listen on {ep} within {timeout_s:.0f} s")

    def start_all(self) -> None:
        self._check_not_running()
        logs = self.dir
        router, *rest = self.services
        router.start(logs)
        self._write_pidfile()
        self._wait_router()
        for svc in rest:
            if svc.name == "actuation" and not truthy(self.o["hw"]):
                self._wait_link()
            svc.start(logs)
            self._write_pidfile()

    def _wait_link(self, timeout_s: float = 60) -> None:
        deadline = time.monotonic() + timeout_s
        sim = next(s for s in self.services if s.name == "sim")
        while not self.link.exists() and time.monotonic() < deadline:
            if not sim.alive():
                raise UpError(f"the sim exited; see {sim.log}")
            time.sleep(0.1)
        if not self.link.exists():
            raise UpError(f"the sim's servo link {self.link} did not appear")

    def _session(self):
        if self.session is None:
            from shared.bus import open_session

            self.session = open_session(connect=[connect_of(self.o["listen"])])
        return self.session

    def _rpc(self, payload: dict, timeout_s: float = 3.0) -> dict:
        from shared.bus import request
        from shared.topics import query_key

        return request(self._session(), query_key(self.o["rig"]), payload, timeout_s=timeout_s)

    def wait_alive(self, timeout_s: float = 120) -> set[str]:
        from shared.bus import alive_services

        want = {s.name for s in self.services if s.name != "router"}
        deadline = time.monotonic() + timeout_s
        alive: set[str] = set()
        while time.monotonic() < deadline and not self.stopping:
            alive = alive_services(self._session(), self.o["rig"], timeout_s=1.0)
            if want <= alive:
                return alive
            self.check_children()
            time.sleep(0.5)
        return alive

    def start_run(self, start: bool = True) -> dict | None:
        """The default run, unless the supervisor continued an unfinished one (then that one is the run);
        None when there is neither and ``start`` is false."""
        try:
            st = self._rpc({"op": "status"}, timeout_s=10)
        except Exception:
            st = {}  # no answer: starting the run (below) says what is wrong
        if st.get("ok") and st.get("run_id") and st.get("state") not in ("stopped", "idle"):
            self.run_id = st["run_id"]
            return {**st, "continued": True}
        if not start:
            return None
        req = {"op": "start", "algo": self.o["algo"], "preset": self.o["preset"]}
        if self.o["task"]:
            req["task"] = self.o["task"]
        if self.o["samples"]:
            req["overrides"] = {"learner.samples": int(self.o["samples"])}
        rep = self._rpc(req, timeout_s=10)
        if not rep.get("ok"):
            raise UpError(f"the supervisor refused the default run: {rep.get('error')}")
        self.run_id = rep["run_id"]
        return rep

    def check_children(self) -> None:
        """Restart services that died on their own (the declared policy), each within its restart budget."""
        now = time.monotonic()
        if self._pidfile_due and now >= getattr(self, "_pidfile_retry_at", 0.0):
            self._pidfile_retry_at = now + 5.0
            self._write_pidfile()
        for svc in self.services:
            if svc.alive() and svc.note_healthy(now):
                print(f"[up] {svc.name} has run {HEALTHY_S:.0f} s since its restart: its restart budget is whole "
                      "again", flush=True)
            if self.stopping or svc.alive() or svc.proc is None:
                continue
            if svc.restarts >= int(self.o["max_restarts"]):
                if svc.next_restart_at != math_inf:
                    print(f"[up] {svc.name} exited ({svc.proc.returncode}) and has used its "
                          f"{svc.restarts} restarts; see {svc.log}", flush=True)
                    svc.next_restart_at = math_inf
                continue
            if svc.next_restart_at == 0.0:
                backoff = min(2.0 ** svc.restarts, 30.0)
                svc.next_restart_at = now + backoff
                print(f"[up] {svc.name} exited ({svc.proc.returncode}); restarting in {backoff:.0f} s "
                      f"(see {svc.log})", flush=True)
            elif now >= svc.next_restart_at:
                extra = []
                if svc.name == "learner" and self.run_id:
                    if rundir.find_checkpoint(self.runs / self.run_id) is not None:
                        extra = ["--resume", str(self.runs / self.run_id)]
                svc.restarts += 1
                svc.next_restart_at = 0.0
                svc.start(self.dir, extra)
                self._write_pidfile()
                if svc.name == "supervisor" and self.run_id:
                    self._continue_at = time.monotonic() + 1.0  # once it answers: continue the run

    def continue_run(self) -> None:
        """A restarted supervisor continues the run from its records (retried until it answers)."""
        if self._continue_at is None or time.monotonic() < self._continue_at:
            return
        try:
            rep = self._rpc({"op": "start", "resume": True, "run_id": self.run_id}, timeout_s=2.0)
        except Exception:
            self._continue_at = time.monotonic() + 1.0
            return
        self._continue_at = None
        if rep.get("ok"):
            print(f"[up] run {self.run_id} continued at step {rep.get('step')}", flush=True)
        else:
            print(f"[up] the restarted supervisor could not continue run {self.run_id}: {rep.get('error')}",
                  flush=True)

    def shutdown(self) -> None:
        """Stop the services; the run is not stopped (the supervisor records it interrupted)."""
        self.stopping = True
        if self.session is not None:
            try:
                self.session.close()
            except Exception:
                pass
            self.session = None
        for svc in reversed(self.services):
            rc = svc.stop()
            if rc is not None:
                print(f"[up] {svc.name} stopped ({rc})", flush=True)
        try:
            self.pidfile.unlink()
        except FileNotFoundError:
            pass
        if self.run_id is not None:
            print(f"[up] run {self.run_id} is interrupted, not stopped: the next `just up` continues it "
                  "(`softstewart run stop` ends it)", flush=True)


math_inf = float("inf")


def up(o: dict[str, str]) -> int:
    u = Up(o)

    def on_signal(signum, frame):
        u.stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        u.start_all()
        mode = "lab rig" if truthy(o["hw"]) else "simulated rig"
        print(f"[up] {mode}: {', '.join(s.name for s in u.services)} starting; logs in {u.dir}/", flush=True)
        alive = u.wait_alive()
        missing = {s.name for s in u.services if s.name != "router"} - alive
        if u.stopping:
            return 0
        if missing:
            print(f"[up] not alive yet: {', '.join(sorted(missing))} (see their logs)", flush=True)
        rep = u.start_run(start=truthy(o["run"]))
        if rep is not None:
            if rep.get("continued"):
                print(f"[up] run {rep['run_id']} continued at step {rep.get('step')} (it was not stopped; "
                      f"`softstewart run stop` ends it): {rep['dir']}/", flush=True)
            else:
                print(f"[up] run {rep['run_id']} started ({o['algo']}, preset {o['preset']}): {rep['dir']}/",
                      flush=True)
            if truthy(o["record"]):
                rec = recorder_service(o, rep["dir"])
                u.services.append(rec)  # stopped first, so the file is finished before the rest goes
                rec.start(u.dir)
                u._write_pidfile()
                print(f"[up] recording the run into {rep['dir']}/recording.mcap", flush=True)
        c = connect_of(o["listen"])
        extra = "" if c == DEFAULTS["listen"] else f" --connect {c}"
        if int(o["dashboard"]):
            host = "127.0.0.1" if o["dashboard_host"] in ("0.0.0.0", "") else o["dashboard_host"]
            print(f"[up] dashboard: http://{host}:{o['dashboard']}/   the run live, with its controls", flush=True)
        logs = "" if o["runs"] == DEFAULTS["runs"] else f" --runs {o['runs']}"
        print(
            "[up] look with:\n"
            f"       softstewart status{extra}        services: alive, rate, last error\n"
            f"       softstewart run status{extra}    the run's phase and step\n"
            f"       softstewart echo learner_stats{extra}\n"
            f"       softstewart report {o['runs']}/<run id>   figures from the run directory\n"
            f"       softstewart logs [SERVICE] -f{logs}    the services' logs\n"
            "[up] Ctrl-C (or `just down`) stops everything",
            flush=True,
        )
        while not u.stopping:
            u.check_children()
            u.continue_run()
            time.sleep(0.2)
        return 0
    except UpError as e:
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    except Exception as e:  # a bus error while starting: say it, then clean up
        print(f"error: {e}", file=sys.stderr, flush=True)
        return 2
    finally:
        u.shutdown()
        print("[up] all stopped", flush=True)


def down(o: dict[str, str], timeout_s: float = 30.0) -> int:
    """Stop what `up` started: SIGTERM to the up process (it stops the rest in order)."""
    pidfile = Path(o["runs"]) / ".up" / "up.pid"
    if not pidfile.exists():
        print("nothing to stop: no `just up` is running (no pid file)")
        return 0
    try:
        data = json.loads(pidfile.read_text())
    except json.JSONDecodeError:
        pidfile.unlink()
        print("removed an unreadable pid file")
        return 0
    pid = data.get("pid")
    try:
        os.kill(pid, signal.SIGTERM)
    except (ProcessLookupError, TypeError):
        # up itself is gone: stop the children it recorded, if they are still ours
        for name, cpid in (data.get("children") or {}).items():
            if _is_ours(cpid):
                os.kill(cpid, signal.SIGTERM)
                print(f"stopped orphaned {name} ({cpid})")
        pidfile.unlink(missing_ok=True)
        return 0
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            print("stopped")
            return 0
        time.sleep(0.2)
    print(f"error: `just up` (pid {pid}) did not stop within {timeout_s:.0f} s", file=sys.stderr)
    return 1


def _is_ours(pid) -> bool:
    """A pid from the pid file still runs one of our services (pids get reused)."""
    try:
        cmd = Path(f"/proc/{int(pid)}/cmdline").read_bytes().split(b"\0")
    except (OSError, ValueError):
        return False
    return b"services.cli" in cmd


def main(argv: list[str] | None = None) -> int:
    try:
        action, o = parse_args(sys.argv[1:] if argv is None else argv)
    except UpError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if action == "help":
        print(__doc__)
        print("options (key=value): " + ", ".join(f"{k}={v!r}" for k, v in DEFAULTS.items()))
        return 0
    if action == "down":
        return down(o)
    return up(o)


if __name__ == "__main__":
    sys.exit(main())
