"""The whole system as separate processes: router, sim, perception, actuation, learner, supervisor.

One run of the arbitrary task with a tiny schedule (a new setpoint every 20
steps, a buckle fault at step 50, a 4-point evaluation of 4 steps each) and a
small NN-MPPI (64 samples, horizon 8). Midway the learner is SIGKILLed: the
plate must hold level, the supervisor must pause the run, and a learner
restarted with ``--resume`` must continue it. At the end the run directory
must hold every transition.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from shared.clock import wait_until
from shared.rundir import find_checkpoint
from tests.procs import REPO

pytestmark = [pytest.mark.timeout(240)]

TRAIN_STEPS = 90
KILL_AT_STEP = 30
FAULT_AT_STEP = 50
EVAL_POINTS = 4
EVAL_STEPS = 4


class Watch:
    """Records (receive time, message) of some topics, from the test's own session."""

    def __init__(self, session, names, rig="sim"):
        from shared.bus import Subscriber

        self.lock = threading.Lock()
        self.items: dict[str, list] = {n: [] for n in names}
        self.subs = [Subscriber(session, n, rig, on_msg=self._cb(n)) for n in names]

    def _cb(self, name):
        def cb(m):
            with self.lock:
                self.items[name].append((time.monotonic(), m))

        return cb

    def get(self, name, since=0.0, until=math.inf):
        with self.lock:
            return [(t, m) for t, m in self.items[name] if since <= t <= until]

    def close(self):
        for s in self.subs:
            s.close()


def rpc(session, payload, timeout_s=5.0):
    from shared.bus import request
    from shared.topics import query_key

    return request(session, query_key("sim"), payload, timeout_s=timeout_s)


def wait_for(pred, timeout_s, what, procs, poll_s=0.05):
    v = wait_until(pred, timeout_s, poll_s)
    if not v:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}\n{procs.dump()}")
    return v


def tilt_rad(truth) -> float:
    r, p, _ = truth.plate_rpy_rad
    return math.hypot(r, p)


def test_full_stack_run_with_fault_eval_and_learner_kill_resume(router, procs, tmp_path):
    from shared.bus import alive_services, open_session

    runs = tmp_path / "runs"
    link = tmp_path / "ttyDXL"
    sup_runs = f'supervisor.runs_dir="{runs}"'
    sim = procs.start("sim", "serve", "--servo-link", str(link), "--connect", router, "--start", "0.06", "-0.04",
                      name="sim")
    procs.start("perception", "--connect", router, name="perception")
    procs.start("supervisor", "--connect", router, "--set", sup_runs, name="supervisor")
    learner = procs.start("learner", "--connect", router, "--set", sup_runs, name="learner")
    sim.wait_for_path(link, 60, logs=procs.dump)
    procs.start("actuation", "--port", str(link), "--connect", router, name="actuation")

    session = open_session(connect=[router])
    watch = Watch(session, ["truth", "telemetry", "command", "setpoint", "schedule", "fault", "state"])
    try:
        wait_for(
            lambda: {"sim", "perception", "actuation", "learner", "supervisor"} <= alive_services(session, "sim"),
            90, "every service to declare liveliness", procs, poll_s=0.3,
        )
        wait_for(lambda: any(m.torque_on for _, m in watch.get("telemetry")), 30, "servo torque on", procs)
        wait_for(lambda: any(m.valid for _, m in watch.get("state")), 60, "valid states from perception", procs)

        # the real entry point starts the run
        start = subprocess.run(
            [sys.executable, "-m", "services.cli", "run", "start", "--algo", "mppi", "--task", "arbitrary",
             "--run-id", "e2e", "--eval-steps", str(EVAL_STEPS), "--connect", router, "--json",
             "--set", f"task.train_steps={TRAIN_STEPS}", "--set", "task.steps_per_setpoint=20",
             "--set", "task.curriculum_steps=60", "--set", f"task.eval_grid_points={EVAL_POINTS}",
             "--set", "task.eval_skip_s=0.0", "--set", f"supervisor.fault_at_step={FAULT_AT_STEP}",
             "--set", "learner.samples=64", "--set", "learner.horizon=8", "--set", "compute.threads=1",
             "--set", "learner.batch_size=32",
             "--set", "learner.updates_per_step=1", "--set", "learner.checkpoint_every_steps=10"],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )
        assert start.returncode == 0, start.stderr + procs.dump()
        reply = json.loads(start.stdout)
        assert reply["run_id"] == "e2e"
        run_dir = Path(reply["dir"])
        t_start = time.monotonic()

        # --- the learner acts and the plate moves ---------------------------------------------
        wait_for(lambda: rpc(session, {"op": "status"})["step"] >= KILL_AT_STEP, 90, f"step {KILL_AT_STEP}", procs)
        cmds = [m for _, m in watch.get("command", t_start) if m.source == "learner"]
        assert len(cmds) >= KILL_AT_STEP
        assert max(abs(a) for m in cmds for a in m.action) > 0.05
        tilts = [tilt_rad(m) for _, m in watch.get("truth", t_start)]
        assert max(tilts) > math.radians(0.5), "the learner's commands did not tilt the simulated plate"

        # --- SIGKILL the learner: plate holds level, run pauses ---------------------------------
        learner.signal(signal.SIGKILL)
        t_kill = time.monotonic()
        learner.wait(10)
        paused = wait_for(
            lambda: (st := rpc(session, {"op": "status"}))["state"] == "paused" and st, 5, "the run to pause", procs
        )
        assert "service:learner" in paused["paused_reasons"]
        t_paused = time.monotonic()
        step_paused = paused["step"]
        hold = wait_for(
            lambda: next((t for t, m in watch.get("telemetry", t_kill) if m.holding_level), None),
            5, "actuation to hold level", procs,
        )
        last_cmd = max(t for t, m in watch.get("command", 0, t_kill + 0.05) if m.source == "learner")
        # actuation levels when commands stop for command_timeout_s (0.2 s) after the last one;
        # its telemetry (10 Hz) reports that up to one period later
        assert last_cmd <= t_kill + 0.05  # nothing from the dead learner but what was in flight
        assert hold - t_kill <= 0.2 + 0.1 + 0.15, f"hold level reported {hold - t_kill:.3f} s after the kill"
        print(json.dumps({"kill_to_hold_reported_s": round(hold - t_kill, 3),
                          "last_command_to_hold_reported_s": round(hold - last_cmd, 3),
                          "kill_to_paused_s": round(t_paused - t_kill, 3)}))
        time.sleep(0.6)
        level = [tilt_rad(m) for t, m in watch.get("truth", hold + 0.4)]
        assert level and max(level) < math.radians(1.5), f"plate not level while holding: {max(level):.4f} rad"
        assert rpc(session, {"op": "status"})["step"] == step_paused  # no steps while paused

        # --- a learner restarted with --resume continues the run -------------------------------
        assert find_checkpoint(run_dir / "learner") is not None
        learner2 = procs.start("learner", "--connect", router, "--set", sup_runs, "--resume", str(run_dir),
                               name="learner2")
        wait_for(lambda: rpc(session, {"op": "status"})["step"] > step_paused + 5, 90, "the resumed run", procs)
        assert "resumed run e2e" in learner2.output()

        # --- to the end: fault, setpoints, evaluation, stop ----------------------------------
        final = wait_for(
            lambda: (st := rpc(session, {"op": "status"}))["state"] == "stopped" and st, 120, "the run to stop", procs
        )
        assert final["train_step"] == TRAIN_STEPS
        # the evaluation's legs, and one step that closes the last leg (where its last action left the puck)
        assert final["step"] == TRAIN_STEPS + EVAL_POINTS * EVAL_STEPS + 1
        assert final["faults"] == [{"step": FAULT_AT_STEP, "kind": "buckle"}]
        assert [m.kind for _, m in watch.get("fault", t_start)] == ["buckle"]
        train_sps = {m.xy_m for _, m in watch.get("setpoint", t_start) if m.phase == "train"}
        assert len(train_sps) >= TRAIN_STEPS // 20
        eval_sched = [m for _, m in watch.get("schedule", t_start) if m.phase == "eval"]
        assert eval_sched and not any(m.learning or m.alpha for m in eval_sched)
        assert t_paused - t_kill < 1.5

        # --- the run directory --------------------------------------------------------------
        rows = [json.loads(x) for x in (run_dir / "transitions.jsonl").read_text().splitlines()]
        assert sorted(r["step"] for r in rows) == list(range(final["step"]))  # every step, once
        assert sum(r["phase"] == "eval" for r in rows) == EVAL_POINTS * EVAL_STEPS + 1  # and the closing step
        done = [r for r in rows if r["reward"] is not None]
        assert len(done) >= final["step"] - 4  # only chain ends (pause, stop, phase change) lack r_{t+1}
        assert all(len(r["obs"]) == 9 and len(r["action"]) == 2 and r["capture_ns"] > 0 for r in rows)
        events = [json.loads(x)["kind"] for x in (run_dir / "events.jsonl").read_text().splitlines()]
        for kind in ("start", "setpoint", "fault", "service_lost", "pause", "service_back", "resume", "train_end",
                     "eval_start", "eval_segment", "eval_end", "stop"):
            assert kind in events, kind
        ev = json.loads((run_dir / "eval.json").read_text())
        assert ev["n_segments"] == EVAL_POINTS and ev["protocol"] == "grid"
        metrics = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert any(m.get("fault") == "buckle" for m in metrics)
        meta = json.loads((run_dir / "run.json").read_text())
        assert meta["status"] == "stopped" and meta["algo"] == "mppi"
        # the sim honoured the evaluation's one release (the grid puts the puck down once, at the centre)
        sim.stop()
        assert '"releases": 1' in sim.output(), sim.output()[-2000:]
    finally:
        watch.close()
        session.close()
