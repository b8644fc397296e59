"""Watchdogs over real processes: rig services that vanish pause the run; when they return it resumes."""

from __future__ import annotations

import json
import time

import pytest

from shared.rundir import find_checkpoint, open_checkpoint
from tests.fake_rig import FakeRigProc, SupervisorClient, start_supervised_pd_stack

pytestmark = [pytest.mark.timeout(120)]


def test_lost_rig_services_pause_the_run_and_their_return_resumes_it(router, procs, tmp_path):
    from shared.bus import Subscriber, open_session

    learner, rig = start_supervised_pd_stack(procs, router, tmp_path)
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)
        supervisor.wait(lambda st: st["state"] == "idle", 30, "the supervisor")
        rep = supervisor.request({"op": "start", "algo": "pd", "run_id": "w", "eval_steps": 3})
        assert rep["ok"], rep
        supervisor.wait(lambda st: st["state"] == "train" and st["step"] >= 10, 60, "training steps")
        rig.signal(9)
        rig.wait(10)
        st = supervisor.wait(lambda st: st["state"] == "paused", 5, "the pause")
        assert {"service:sim", "service:perception", "service:actuation"} <= set(st["paused_reasons"])
        step = st["step"]
        time.sleep(1.0)
        assert supervisor.status()["step"] == step
        rig2 = FakeRigProc("--connect", router, name="fake_rig2")
        procs.items.append(rig2)
        supervisor.wait(lambda st: st["state"] == "train" and st["step"] > step + 5, 30, "the resumed run")

        # an evaluation on request: the learner acts without exploring, then training goes on
        stats = Subscriber(s, "learner_stats", "sim")
        rep = supervisor.request({"op": "eval"})
        assert rep["ok"] and rep["state"] == "eval", rep
        t_eval = time.monotonic()
        st = supervisor.wait(lambda st: st["state"] == "train" and st["evals_done"] == 1, 60, "the evaluation to end")
        assert st["train_step"] < st["step"]  # evaluation steps are steps, not training steps
        modes = set()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and "train" not in modes:
            m = stats.wait_next(2.0)
            if m is not None:
                modes.add(m.mode)
        stats.close()
        assert "train" in modes
        ev = json.loads((tmp_path / "w" / "eval.json").read_text())
        assert ev["n_segments"] == 6 and ev["protocol"] == "corners"
        assert time.monotonic() - t_eval < 60

        # SIGTERM: the learner writes its checkpoint and exits cleanly
        before = supervisor.status()["step"]
        learner.signal(15)
        assert learner.wait(30) == 0, learner.output()
        ck = open_checkpoint(find_checkpoint(tmp_path / "w"))
        assert ck.dir.parent == tmp_path / "w" / "learner" / "checkpoints"
        meta = ck.meta
        assert meta["run_id"] == "w" and meta["algo"] == "pd" and meta["schedule_step"] >= before - 2
        assert meta["observed"] >= 10 and ck.agent_path.stat().st_size > 0


def test_a_supervisor_that_dies_stops_the_learner_and_a_new_one_continues_the_run(router, procs, tmp_path):
    from shared.bus import Subscriber, open_session

    sup_proc = procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor")
    procs.start("learner", "--connect", router, "--set", f'supervisor.runs_dir="{tmp_path}"', name="learner")
    procs.items.append(FakeRigProc("--connect", router, name="fake_rig"))
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)

        def ask(payload):
            return supervisor.request(payload, timeout_s=2.0, retry_s=30.0)

        assert ask({"op": "start", "algo": "pd", "run_id": "k"})["ok"]
        deadline = time.monotonic() + 60
        # past step 15 before the kill: what the new supervisor resumes from may lag the sim's
        # step count by the last control period or two, and it must still be well past 0
        while ask({"op": "status"})["step"] < 15 and time.monotonic() < deadline:
            time.sleep(0.2)
        cmds = []
        sub = Subscriber(s, "command", "sim", on_msg=lambda m: cmds.append(time.monotonic()))
        sup_proc.signal(9)
        sup_proc.wait(10)
        t_kill = time.monotonic()
        time.sleep(3.0)
        # without a fresh schedule the learner holds (learner_service.schedule_max_age_s = 1 s); the margin
        # beyond that second covers one control period and scheduling delays on a loaded 2-core machine
        late = [t - t_kill for t in cmds if t > t_kill + 2.0]
        assert not late, f"the learner kept acting without a supervisor: commands {late} s after the kill"
        procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), name="supervisor2")
        rep = ask({"op": "start", "resume": True, "run_id": "k"})
        assert rep["ok"] and rep["step"] >= 10, rep
        step0 = rep["step"]
        deadline = time.monotonic() + 30
        while ask({"op": "status"})["step"] < step0 + 10 and time.monotonic() < deadline:
            time.sleep(0.2)
        st = ask({"op": "stop"})
        sub.close()
    assert st["step"] >= step0 + 10, procs.dump()
    steps = [json.loads(x)["step"] for x in (tmp_path / "k" / "transitions.jsonl").read_text().splitlines()
             if x.endswith("}")]
    assert len(steps) == len(set(steps)) and max(steps) >= step0 + 9  # no step recorded twice
    events = [json.loads(x)["kind"] for x in (tmp_path / "k" / "events.jsonl").read_text().splitlines()]
    assert "continue" in events and events[-1] == "stop"


def test_on_the_lab_rig_evaluation_releases_are_asked_of_the_operator(router, procs, tmp_path):
    from shared.bus import Subscriber, open_session

    procs.start("supervisor", "--connect", router, "--runs-dir", str(tmp_path), "--lab", name="supervisor")
    procs.start("learner", "--connect", router, "--set", f'supervisor.runs_dir="{tmp_path}"', name="learner")
    procs.items.append(FakeRigProc("--connect", router, name="fake_rig"))
    with open_session(connect=[router]) as s:
        supervisor = SupervisorClient(s, procs)
        alerts, releases = [], []
        subs = [Subscriber(s, "alert", "sim", on_msg=alerts.append),
                Subscriber(s, "release", "sim", on_msg=releases.append)]
        rep = supervisor.request({"op": "start", "algo": "pd", "run_id": "lab", "eval_steps": 2,
                                  "overrides": {"task.train_steps": 10}}, timeout_s=2.0, retry_s=30.0)
        assert rep["ok"], rep
        st = supervisor.wait(lambda st: st["state"] == "stopped", 60, "the run's end")
        for sub in subs:
            sub.close()
    assert st["evals_done"] == 1, procs.dump()
    asks = [a.message for a in alerts if a.source == "supervisor" and "put the puck" in a.message]
    assert len(asks) == 6 and not releases  # six corners, nothing a sim would honour
